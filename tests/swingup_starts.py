"""Swing-ups from many hanging starts on the lockstep HIL bench, through the daemon, one line each.

    python -m tests.swingup_starts --starts 20 --swing 0.2 --rate 0.5 --seconds 40

Each start is the HIL rig hanging with a seeded random swing (up to ``--swing`` rad and
``--rate`` rad/s), the daemon with the shipped settings and ``--autostart swingup``; the line
says when the law caught it, how many catches failed, the cart's largest excursion and the
largest angle from upright over the last 30 s (balanced if small). Not a test: the figures
for docs/swing-up.md and the issue notes.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np

from rtctl.runtime.telemetry import load_meta
from tests.rig_runs import batch_run, daemon_sections, rig_doc


def one_start(workdir: Path, seed: int, swing_rad: float, rate_rad_s: float, seconds: float,
              swingup: dict | None = None) -> dict:
    doc = rig_doc(lockstep=True, initial="hanging", hold="none")
    doc["rig"].update(initial_seed=seed, hanging_swing_rad=swing_rad, hanging_rate_rad_s=rate_rad_s)
    summary, log, truth = batch_run(workdir, doc, daemon_sections(lockstep=True, swingup=swingup or {"gains": "tuned"}),
                                    seconds, autostart="swingup")
    events = [e["text"] for e in load_meta(Path(summary["files"]["npz"]).parent)["events"]]
    caught = [e for e in events if e.startswith("caught at cycle") and "from the swing" in e]
    after = float(caught[-1].split(" s after swingup")[0].rsplit(", ", 1)[1]) if caught else math.nan
    theta, x = truth["sync_x"][:, 1], truth["sync_x"][:, 0]
    last = theta[-min(len(theta), 30_000):]
    return {"seed": seed, "fault": summary["fault"]["reason"] if summary["fault"] else None, "caught_s": after,
            "failed_catches": sum("the catch failed" in e for e in events),
            "peak_abs_x_m": float(np.max(np.abs(x))),
            "last_30s_max_abs_theta": float(np.max(np.abs((last + math.pi) % (2 * math.pi) - math.pi)))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=20)
    parser.add_argument("--swing", type=float, default=0.2, help="largest initial swing about hanging [rad]")
    parser.add_argument("--rate", type=float, default=0.5, help="largest initial rate [rad/s]")
    parser.add_argument("--seconds", type=float, default=40.0, help="each run's length (the swing included)")
    parser.add_argument("--gains", default="tuned", help="the swing-up file (default: the shipped one)")
    parser.add_argument("--method", default="auto", choices=("auto", "plan", "energy"),
                        help="swingup.method: the file's plan if it has one (auto), or the energy law")
    args = parser.parse_args()
    swingup = {"gains": args.gains, "method": args.method}
    rows = []
    with tempfile.TemporaryDirectory(prefix="rtctl-swingup-starts-") as tmp:
        for seed in range(1, args.starts + 1):
            row = one_start(Path(tmp) / str(seed), seed, args.swing, args.rate, args.seconds, swingup)
            rows.append(row)
            print(f"start {seed:2d}: {row['fault'] or 'no fault'}; caught {row['caught_s']:.2f} s after swingup, "
                  f"{row['failed_catches']} failed catches, peak |x| {row['peak_abs_x_m']:.3f} m, "
                  f"last 30 s max |theta| {row['last_30s_max_abs_theta']:.4f} rad", flush=True)
    caught = [r for r in rows if r["fault"] is None and math.isfinite(r["caught_s"])]
    times = [r["caught_s"] for r in caught]
    print(f"{len(caught)} of {len(rows)} caught without a fault"
          + (f", {min(times):.2f}-{max(times):.2f} s after swingup" if times else "")
          + f"; peak |x| {max(r['peak_abs_x_m'] for r in rows):.3f} m")


if __name__ == "__main__":
    main()
