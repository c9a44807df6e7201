"""Test set-up shared by every test module."""

import os
from pathlib import Path

# Generated kernels go to a cache inside the checkout (persistent between local
# runs, fresh on a clean CI clone) unless the caller chose one.
os.environ.setdefault("RTCTL_CACHE_DIR", str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "rtctl-kernels"))


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _no_process_outlives_its_test():
    """A rig or a daemon a test started is killed at its end, passed or failed."""
    yield
    from rtctl.harness import kill_leftovers

    kill_leftovers()


@pytest.fixture
def cheap_certificates(monkeypatch):
    """The certificates of ``rtctl tune`` and ``rtctl report`` (run in-process) with the 2-D
    region on a 9 x 9 grid of the same span (the report's is 25 x 25) and the RMS input at rest
    over 20 s runs (REST_S is 60): every key and figure is there, computed as before on fewer and
    shorter runs. For the tests of what a command does with certificates (phases, files, keys,
    figures drawn), not of their values."""
    from rtctl.design import certificate, run

    full_grid = certificate.default_grid
    monkeypatch.setattr(certificate, "REST_S", 20.0)
    monkeypatch.setattr(certificate, "default_grid", lambda plant, points=9: full_grid(plant, points))
    monkeypatch.setattr(run, "default_grid", certificate.default_grid)


# Modules with a test over 1 s, or over 3 s in all (`pytest -n auto --durations=0`): the rest
# is the edit loop's `-m quick` set, under a minute with a core busy.
NOT_QUICK = frozenset("""
test_bench_first_sample test_bench_kernel_baseline test_bench_lockstep test_bench_reboot test_bench_startup
test_board_build test_c_driver_differential test_c_driver_lockstep test_certificate test_cli test_cli_conventions
test_cycle_estimator test_daemon test_daemon_notify test_daemon_paths test_daemon_record test_daemon_signal_modes
test_driver_reboot test_encoder_check test_estimate test_export test_hil_cli test_hil_rig test_imports_resolve
test_kernel test_law test_limit test_live_child test_loop test_plot_run test_polish test_profile
test_protocol_cantools_codec test_protocol_fuzz test_protocol_njit_frames test_protocol_roundtrip test_report
test_rest_stage test_scope_browser test_scope_cli test_scope_clients test_scope_live test_sim_cli test_strict_json
test_telemetry_rotation test_tune test_two_rigs test_swingup test_swingup_limit test_swingup_track
test_swingup_hil test_catch_band
""".split())


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.stem not in NOT_QUICK and not any(item.get_closest_marker(m) for m in ("slow", "heavy", "realtime")):
            item.add_marker(pytest.mark.quick)
