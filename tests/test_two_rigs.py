"""Two rigs on one PC and one bus (issue 33): nodes 0 and 1, two HIL rigs and two daemons on
one python-can udp_multicast bus in one private network namespace, both balancing on the
wall clock (``realtime``; run under ``flock /tmp/rtctl-wallclock.lock``).

Judged from each rig's ground truth (its pendulum never left the angle window) and each
daemon's summary (no fault, RUNNING the whole run); no latency is asserted. The VM stalls
for ~100 ms now and then (docs/several-rigs.md), which the driver's watchdog rightly
stops: an attempt that tripped on missing SENSORs or the driver's watchdog is printed and
the run tried again, up to five times; any other failure fails at once. When all five
tripped so, the machine is probed alone (a 1 ms SCHED_FIFO sleeper on each CPU, 20 s): the
test is skipped, with the figures, only if the machine by itself then stalls longer than
the 20 ms watchdog; otherwise it fails.
"""

from __future__ import annotations

import os

import pytest

from tests.two_rigs import SECONDS, format_results, machine_stall_ms, run_shipped_examples, run_two_rigs

pytestmark = pytest.mark.realtime


def _need_root_and_two_cpus() -> None:
    if os.geteuid() != 0:
        pytest.skip("udp_multicast needs a private network namespace, which needs root")
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("two rigs need two CPUs: each loop its own")


# A trip of this kind is the loop's safety doing its job through a stall of the machine
# (a stalled rig or loop); any other failure is the software's and is not tried again.
MACHINE_STALL_TRIPS = ("sensor missing", "watchdog")  # matched in lower case: "driver fault: WATCHDOG"
# After five attempts that all tripped on stalls: the machine is probed alone for PROBE_S; the
# test is skipped, saying so, only if it then stalls longer than the shipped driver watchdog.
PROBE_S = 20.0
STALL_BEYOND_WATCHDOG_MS = 20.0


def _until_both_balance(run, tmp_path, attempts: int = 5) -> list[dict]:
    failures = []
    for attempt in range(attempts):
        results = run(tmp_path / f"attempt{attempt}")
        print(format_results(results))
        if all(r["balanced"] for r in results):
            return results
        failures.append(f"attempt {attempt + 1}: " + "; ".join(f"node {r['node']}: {r['verdict']}" for r in results))
        if not all(r["balanced"] or any(trip in (r.get("fault") or "").lower() for trip in MACHINE_STALL_TRIPS)
                   for r in results):
            raise AssertionError("a rig failed other than by a stall:\n" + "\n".join(failures))
    stall_ms = machine_stall_ms(PROBE_S)
    if stall_ms > STALL_BEYOND_WATCHDOG_MS:
        pytest.skip(f"every attempt tripped on a stall, and with nothing of ours running a 1 ms SCHED_FIFO "
                    f"sleeper on this machine then woke {stall_ms:.0f} ms late (over {PROBE_S:g} s): longer than "
                    f"the shipped 20 ms driver watchdog, which no software rides through:\n" + "\n".join(failures))
    raise AssertionError(f"every attempt tripped on a stall, yet the machine alone stalled at most {stall_ms:.1f} "
                         f"ms just after:\n" + "\n".join(failures))


def test_two_planned_rigs_balance_side_by_side_while_the_second_comes_and_goes(tmp_path):
    """Node 0 placed by the plan and balancing; 5 s later node 1 comes up, planned with node
    0's loop in sight (its loop on the other CPU), balances 30 s beside it and stops; node 0
    balances on through node 1's start-up, arm, start and shutdown. (The soak is
    ``python -m tests.two_rigs --seconds S --stagger S``.)"""
    _need_root_and_two_cpus()
    results = _until_both_balance(lambda where: run_two_rigs(where, 30.0, SECONDS["plan"], stagger_s=5.0),
                                  tmp_path)
    node0, node1 = results
    assert node0["ran_s"] >= 39.0 and node1["ran_s"] >= 29.0
    cpus0, cpus1 = (r["placement"].split("loop on ")[1].split("]")[0] for r in results)
    assert cpus0 != cpus1  # each loop on a CPU of its own


def test_the_shipped_node_examples_balance_side_by_side(tmp_path):
    """rtctl/examples/rig-cartpole{,-node1}.toml with hil/examples/cartpole-udp{,-node1}.toml,
    started as their headers say, 50 s (node 0's impulse at 47 s included)."""
    _need_root_and_two_cpus()
    results = _until_both_balance(lambda where: run_shipped_examples(where, 50.0), tmp_path)
    assert all(r["ran_s"] >= 49.0 for r in results)
