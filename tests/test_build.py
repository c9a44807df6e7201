"""The rig PC's lean install (issue 34, item 6): the shipped generated sources are current,
a cache miss takes them instead of deriving with sympy, and the daemon and the HIL rig
run with sympy, scipy and casadi absent (``rtctl build`` first, as under systemd)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from plants import codegen
from rtctl.build import missing_shipped, refresh_shipped
from rtctl.harness import DaemonProcess, RigProcess, daemon_config
from tests.rig_runs import daemon_sections

ROOT = Path(__file__).resolve().parent.parent
DESIGN_ONLY = ("sympy", "scipy", "casadi")

# A sitecustomize that makes the design tools absent, as on `pip install rtctl`; every
# attempt is written to stderr with the frame that made it (numba probes scipy on its own).
BLOCKER = f'''
import sys, traceback
class _Absent:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {DESIGN_ONLY!r}:
            frames = [f"{{f.filename}}:{{f.lineno}}" for f in traceback.extract_stack()[:-1]]
            sys.stderr.write("ABSENT " + name + " from " + " < ".join(reversed(frames[-12:])) + "\\n")
            raise ImportError("not installed: " + name)
sys.meta_path.insert(0, _Absent())
'''


def test_the_shipped_generated_sources_match_the_code_that_derives_them():
    missing = missing_shipped()
    assert not missing, ("the shipped generated sources are stale (their keys changed): run "
                         "`rtctl build --refresh-shipped` and commit plants/generated/\n" + "\n".join(missing))


def test_deriving_the_cartpole_again_gives_the_shipped_files_byte_for_byte(tmp_path):
    other = tmp_path / "rtctl_kernel_of_another_plant.py"
    other.write_text("")
    written = refresh_shipped(["cartpole"], target=tmp_path)
    assert len(written) == 3  # the model and its two kernels
    assert other.exists()  # refreshing one plant leaves the others' files
    for path in written:
        assert path.read_bytes() == (codegen.SHIPPED_DIR / path.name).read_bytes(), path.name


def test_a_cache_miss_takes_the_shipped_module_instead_of_deriving_it(tmp_path, monkeypatch):
    monkeypatch.setenv("RTCTL_CACHE_DIR", str(tmp_path))
    shipped = sorted(codegen.SHIPPED_DIR.glob("rtctl_plant_*.py"))[0]
    prefix, key = shipped.stem.rsplit("_", 1)
    module = codegen.import_cached_module(prefix, key)
    assert module is not None and (tmp_path / shipped.name).read_bytes() == shipped.read_bytes()
    assert codegen.import_cached_module(prefix, "0" * 20) is None  # neither cached nor shipped


def _absent_design_tools(tmp_path: Path) -> dict[str, str]:
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCKER)
    return {"PYTHONPATH": str(site), "RTCTL_CACHE_DIR": str(tmp_path / "cache")}


def _design_imports_by_rtctl(text: str) -> list[str]:
    """The attempts to import a design tool made by the project's own code (not numba's probes)."""
    ours = ("/rtctl/", "/plants/", "/hil/", "/firmware_protocol/")
    return [line for line in text.splitlines() if line.startswith("ABSENT ")
            and any(part in line.split(" < ")[0] for part in ours)]


@pytest.mark.heavy
def test_without_sympy_scipy_or_casadi_build_then_the_daemon_under_systemd_balances_the_hil_rig(tmp_path):
    env = _absent_design_tools(tmp_path)
    doc = tomllib.loads((ROOT / "hil/examples/cartpole-serial.toml").read_text())
    doc["rig"]["clock"] = "lockstep"
    rig = RigProcess(tmp_path, doc, duration_s=300)
    try:
        info = rig.wait_ready(180)
        config = daemon_config(tmp_path, info, {**daemon_sections(lockstep=True), "rig": {"plant": "cartpole"}})
        systemd = {**env, "INVOCATION_ID": "0123456789abcdef"}
        refused = DaemonProcess(tmp_path, config, "--no-socket", env=systemd, name="unbuilt")
        rc, _, stderr = refused.wait(timeout_s=120)
        assert rc == 1 and "is not built for this user" in stderr and "rtctl build --config" in stderr, stderr[-800:]

        build = subprocess.run([sys.executable, "-m", "rtctl.cli", "build", "--config", str(config)],
                               env={**os.environ, **env}, capture_output=True, text=True, timeout=600)
        assert build.returncode == 0, build.stderr[-2000:]
        assert "built (cartpole, backstepping)" in build.stdout
        check = subprocess.run([sys.executable, "-m", "rtctl.cli", "build", "--check", "--config", str(config)],
                               env={**os.environ, **env}, capture_output=True, text=True, timeout=300)
        assert check.returncode == 0 and ": built" in check.stdout, check.stdout + check.stderr[-800:]

        daemon = DaemonProcess(tmp_path, config, "--autostart", "start", "--duration", "3", "--no-socket", "--json",
                               env=systemd)
        rc, stdout, stderr = daemon.wait(timeout_s=300)
    finally:
        rig.stop()
    assert rc == 0, stderr[-2000:]
    summary = json.loads(stdout)
    assert summary["fault"] is None and summary["performance"]["balanced_s"] > 2.5
    logs = build.stderr + stderr + rig.log_path.read_text()
    assert "ABSENT" in logs  # the blocker was in place (numba looks for scipy by itself)
    assert _design_imports_by_rtctl(logs) == []
