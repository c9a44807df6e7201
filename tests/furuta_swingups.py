"""Furuta swing-ups from hanging through the daemon on the lockstep HIL, under the 1 N m motor:
``python -m tests.furuta_swingups [--runs 20] [--seconds 12]``. Half the runs start as the
shipped HIL example hangs (up to 0.03 rad, 0.1 rad/s), half with random swings up to 0.2 rad
and 0.5 rad/s (seeds 0 .. runs - 1); each line says which law swung, when the law caught (and
that over the minimum time), the peak torque and arm angle, and how upright the last 2 s were."""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import tomllib
from pathlib import Path

import numpy as np

from rtctl.runtime.telemetry import load_meta
from tests.rig_runs import batch_run, daemon_sections, rig_doc

REPO = Path(__file__).resolve().parent.parent
SHIPPED = tomllib.loads((REPO / "rtctl/tuned/furuta-swingup.toml").read_text())["swingup"]


def one_run(workdir: Path, seed: int, swing: float, rate: float, seconds: float) -> dict:
    doc = rig_doc("furuta", lockstep=True, initial="hanging", hold="none")
    doc["rig"].update(initial_seed=seed, hanging_swing_rad=swing, hanging_rate_rad_s=rate)
    sections = daemon_sections(lockstep=True, controller={"force_limit_n": 0.0}, swingup={"gains": "tuned"})
    summary, log, truth = batch_run(workdir, doc, sections, seconds, autostart="swingup")
    events = [e["text"] for e in load_meta(Path(summary["files"]["npz"]).parent)["events"]]
    swung = next(e for e in events if e.startswith("swinging up"))
    caught = [e for e in events if e.startswith("caught at cycle")]
    after = float(caught[0].split("s after swingup")[0].rsplit(",", 1)[1]) if caught else math.nan
    theta = truth["sync_x"][:, 1]
    upright = (theta + math.pi) % (2 * math.pi) - math.pi
    return {"seed": seed, "swing": [swing, rate], "law": "plan" if "tracking" in swung else "energy",
            "caught_s": after, "over_limit": after / float(SHIPPED["certificate"]["limit_feasible_s"]),
            "fault": summary["fault"], "catches": len(caught), "peak_torque": float(np.max(np.abs(log["force_cmd"]))),
            "peak_phi": float(np.max(np.abs(truth["sync_x"][:, 0]))),
            "last_2s_theta": float(np.max(np.abs(upright[-2000:])))}


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.furuta_swingups", description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20, help="runs (default 20: 10 as the example hangs, 10 swinging)")
    ap.add_argument("--seconds", type=float, default=12.0, help="each run's length in rig seconds (default 12)")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="furuta-swingups-") as tmp:
        for seed in range(args.runs):
            swing, rate = (0.03, 0.1) if seed < args.runs // 2 else (0.2, 0.5)
            rows.append(one_run(Path(tmp) / str(seed), seed, swing, rate, args.seconds))
            print(json.dumps(rows[-1]), flush=True)
    good = [r for r in rows if r["fault"] is None and r["last_2s_theta"] < 0.02]
    print(f"{len(good)}/{len(rows)} swung up, caught and balanced to the end")
    for law in ("plan", "energy"):
        runs = [r for r in rows if r["law"] == law]
        if runs:
            print(f"{law}: {len(runs)} runs, caught {min(r['caught_s'] for r in runs):.2f}-"
                  f"{max(r['caught_s'] for r in runs):.2f} s, {max(r['over_limit'] for r in runs):.2f} x the minimum "
                  f"time at worst")
    return 0 if len(good) == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
