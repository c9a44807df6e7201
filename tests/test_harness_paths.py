"""The harness (what `rtctl demo` and the benches start) writes configs whose paths hold
wherever the process reading them resolves relative ones: `rtctl demo` with its default,
relative `--out demo-out` used to hand the daemon `demo-out/x/rig.sock`, which the daemon
(resolving against the config file's directory) made `demo-out/x/demo-out/x/rig.sock`."""

from __future__ import annotations

from pathlib import Path

from rtctl.config import load_config
from rtctl.harness import daemon_config


def test_a_relative_workdir_gives_the_daemon_the_paths_the_caller_means(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    workdir = Path("demo-out") / "cartpole-tuned"
    workdir.mkdir(parents=True)
    info = {"transport": "serial", "serial_path": "/dev/null"}
    cfg = load_config(daemon_config(workdir, info, {}))
    assert Path(cfg.daemon.socket) == tmp_path / "demo-out" / "cartpole-tuned" / "rig.sock"
    assert Path(cfg.telemetry.path) == tmp_path / "demo-out" / "cartpole-tuned" / "rig-runs"


def test_a_rig_either_makes_its_own_namespace_or_joins_one(tmp_path):
    import pytest

    from rtctl.harness import LIVE, RigProcess

    before = set(LIVE)
    with pytest.raises(ValueError, match="not both"):
        RigProcess(tmp_path, {"rig": {"plant": "cartpole"}}, duration_s=1, netns=True, join_netns_pid=1)
    assert set(LIVE) == before  # refused before anything started
