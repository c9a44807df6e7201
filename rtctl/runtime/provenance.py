"""What a run directory keeps so that the run can be understood later: the rig config
and the controller file as they were used (copies, with their SHA-256), the config as
the daemon read it (every key, defaults included), the rtctl version and commit, and
the versions of the packages the loop runs on. Written before anything reaches the
wire; docs/telemetry.md lists the files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import platform
import shutil
import socket
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from ..jsonout import strict_dumps

PROVENANCE_FILE = "provenance.json"
EFFECTIVE_CONFIG = "rig-config-effective.toml"
PACKAGES = ("numpy", "numba", "python-can", "pyserial", "cantools", "pydantic", "llvmlite")
_REPO = Path(__file__).resolve().parents[2]


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            digest.update(block)
    return digest.hexdigest()


def git_commit() -> str | None:
    """The commit of the checkout rtctl runs from (an editable install), with ``-dirty``
    when it has changes; None when it is not a git checkout."""
    if not (_REPO / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(_REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(_REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "")


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _effective_toml(cfg: Any) -> str:
    import tomli_w

    def plain(value: Any) -> Any:
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, float) and value != value:
            return "nan"
        return value

    sections = {f.name: {k: plain(v) for k, v in dataclasses.asdict(getattr(cfg, f.name)).items() if v is not None}
                for f in dataclasses.fields(cfg)}
    return tomli_w.dumps(sections)


def controller_file(cfg: Any) -> Path | None:
    """The controller file the rig config names ("tuned" and "tuned-lqr": the shipped
    one for its plant); None for the book's gains."""
    spec = cfg.controller.gains
    if spec == "book":
        return None
    if spec in ("tuned", "tuned-lqr"):
        from ..controller.gains import TUNED_DIR

        return TUNED_DIR / f"{cfg.rig.plant}{'' if spec == 'tuned' else '-lqr'}.toml"
    return Path(spec)


def write_provenance(run_dir: Path, cfg: Any, config_path: str | Path | None = None) -> dict[str, Any]:
    """Copy the files a run used into ``run_dir`` and write provenance.json; returns its
    content (the sidecar's meta carries it too). OSError when the directory is unusable."""
    files = []
    for role, path in (("rig_config", config_path), ("controller", controller_file(cfg))):
        if path is None or not Path(path).is_file():
            continue
        source = Path(path).resolve()
        copy = f"used-{role.replace('_', '-')}-{source.name}"
        shutil.copyfile(source, run_dir / copy)
        files.append({"role": role, "path": str(source), "sha256": sha256_of(run_dir / copy), "copy": copy})
    (run_dir / EFFECTIVE_CONFIG).write_text(_effective_toml(cfg))
    files.append({"role": "effective_config", "path": None, "sha256": sha256_of(run_dir / EFFECTIVE_CONFIG),
                  "copy": EFFECTIVE_CONFIG})
    record = {
        "rtctl_version": _version("rtctl"),
        "git_commit": git_commit(),
        "python": sys.version.split()[0],
        "packages": {name: _version(name) for name in PACKAGES},
        "host": socket.gethostname(),
        "kernel": platform.release(),
        "started_unix": time.time(),
        "files": files,
    }
    (run_dir / PROVENANCE_FILE).write_text(strict_dumps(record, indent=1))
    return record
