"""``rtctl profile``: does this PC hold the loop rate? Kernel, wake-up and I/O figures,
each beside the baseline measured in the same run, and the context that explains them.

1. kernel: ns per cycle of the configured controller from the loop's own call
   site (the one compiled cycle decision: SENSOR frame -> estimate -> law ->
   checks -> COMMAND frame), and of the law alone from inside Numba (the floor);
2. loop: wake-up lateness at the rate without RT settings, and with the daemon's
   RT settings for both waits (``sleep``: clock_nanosleep; ``spin``: sleep until
   ``loop.spin_us`` before the deadline, then spin), with the CPU each costs;
3. I/O: SYNC sent -> SENSOR received -> COMMAND sent of the real control loop
   against a peer in another process (the minimal responder, or the HIL rig with
   ``target = "hil"``) over a pty or udp_multicast, and the raw ping-pong of
   pre-encoded frames over the same link, with the ratio (the first
   ``WARMUP_CYCLES`` of every block, raw and loop, are reported apart), and
   each baseline's noise floor: its even blocks against its odd ones;
4. cyclictest (Debian ``rt-tests``) at the same interval and scheduling class
   when it is on PATH, with the ratio of p99s;
5. context: page faults and context switches (getrusage), CPU steal time
   (/proc/stat: this VM stalls ~100 ms several times a minute, so a maximum
   without the steal beside it misleads), kernel version and preemption model,
   which RT settings were granted.

Each baseline runs in blocks alternating with what it is the baseline of
(cyclictest with the loop's wake-ups, the raw ping-pong with the loop), so a
burst of background load lands on both: on a shared 2-core VM, baselines
measured a few seconds apart gave ratios from 0.6x to 1.6x for the same code.

Histograms are HdrHistogram (``hdrhistogram``), exported as ``.hgrm``; the PNG is
an OSADL-style latency plot with a log count axis. Figures are printed, never
asserted.

The package, by job: :mod:`.stats` (histograms and ratios), :mod:`.kernel_cost`,
:mod:`.wakeup` (wake-up lateness, cyclictest), :mod:`.roundtrip` (the peer, the raw
ping-pong and the loop over the same link), :mod:`.context` (steal time, preemption
model), :mod:`.run` (the whole profile, its blocks and budget), :mod:`.figures` (the table
and the plot).
"""

from .figures import format_profile, plot_histograms
from .run import profile
from .stats import histogram_of, ratio, spread, summarize, write_hgrm

__all__ = ["format_profile", "histogram_of", "plot_histograms", "profile", "ratio", "spread", "summarize",
           "write_hgrm"]
