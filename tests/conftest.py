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
