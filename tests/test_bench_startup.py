"""``rtctl bench startup``: cold and warm ``rtctl sim`` in fresh processes with their own caches
(the processes are stubbed here: the figures are printed, never asserted)."""

import json

from rtctl import bench
from rtctl.cli import main


def test_startup_bench_runs_rtctl_sim_cold_then_warm_in_its_own_empty_caches(monkeypatch, capsys):
    calls = []

    def fake_run(argv, env):
        calls.append((list(argv[-2:]), env["RTCTL_CACHE_DIR"], env["NUMBA_CACHE_DIR"]))
        return (5.0 if len(calls) == 1 else 0.8), 0, ""

    monkeypatch.setattr(bench, "_timed_run", fake_run)
    monkeypatch.setattr(bench, "_ready_seconds", lambda name, env: 0.7)
    monkeypatch.setattr(bench, "daemon_startup", lambda repeats: {
        "command": "rtctl daemon --autostart (kernel cached)", "ready_s": [0.9], "armed_s": [1.0],
        "armed_median_s": 1.0, "baseline_import_numpy_numba_s": 0.5, "armed_vs_baseline": 2.0})
    assert main(["bench", "startup", "--repeats", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    row = result["rows"][0]
    assert row["command"] == "rtctl sim cartpole" and row["cold_s"] == 5.0 and row["warm_s"] == [0.8, 0.8]
    assert [c[0] for c in calls] == [["sim", "cartpole"]] * 3
    assert len({c[1] for c in calls}) == 1 and calls[0][1] != calls[0][2]  # one fresh cache for the three runs
    assert "steal_percent" in result and "loadavg_1min_before" in result
    text = bench.format_startup_bench(result)
    assert "rtctl sim cartpole" in text and "5.0s" in text and "0.80s" in text
    assert "armed after 1.00 s" in text and "ratio 2.00x" in text


def test_the_daemon_is_timed_from_launch_to_ready_and_to_armed_beside_a_bare_import():
    """Real processes: the daemon against the minimal responder on a pty (figures printed by
    the command, not asserted here; only that they are there and in order)."""
    result = bench.daemon_startup(repeats=1)
    assert len(result["ready_s"]) == len(result["armed_s"]) == 1
    assert 0 < result["ready_s"][0] <= result["armed_s"][0]
    assert result["baseline_import_numpy_numba_s"] > 0
    assert result["armed_vs_baseline"] == result["armed_median_s"] / result["baseline_import_numpy_numba_s"]


def test_a_failing_sim_is_reported_not_timed(monkeypatch, capsys):
    monkeypatch.setattr(bench, "_timed_run", lambda argv, env: (0.1, 2, "rtctl: error: boom\n"))
    assert main(["bench", "startup"]) == 1
    assert "rtctl sim cartpole failed (exit 2)" in capsys.readouterr().err
