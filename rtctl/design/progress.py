"""What ``rtctl tune`` shows while it runs: progress by phase on stderr, and an estimate of
the whole run's time from the first search's pace (each phase's cost counted in search
candidates)."""

from __future__ import annotations

import time
from typing import Callable

from .run import TuneRequest


class ProgressPrinter:
    """Progress of ``rtctl tune`` on stderr, by phase: a bar on a terminal (tqdm), else a
    line when a phase starts, at its first step and every ~10 s (with the pace). Once the
    first search has reported twice it prints an estimate of the whole run. A phase's first
    report comes after its first batch of work, so the pace is measured from that report
    on (from the first alone it would be zero)."""

    def __init__(self, stream, *, tty: bool | None = None, estimate: Callable[[float], float] | None = None) -> None:
        self.stream = stream
        self.tty = stream.isatty() if tty is None else tty
        self.phase: str | None = None
        self.first_done = 0
        self.bar = None
        self.t_phase = self.t_line = time.perf_counter()
        self.t0 = time.perf_counter()
        self.estimate = estimate
        self.estimated = False

    def __call__(self, phase: str, done: int, total: int, note: str) -> None:
        now = time.perf_counter()
        if phase != self.phase:
            self.close()
            self.phase, self.t_phase, self.t_line, self.first_done = phase, now, now, done
            if self.tty:
                from tqdm import tqdm

                self.bar = tqdm(total=total or None, desc=phase, file=self.stream, leave=False, mininterval=0.2)
            else:
                print(f"rtctl tune: {phase}: {total} steps" if total else f"rtctl tune: {phase}", file=self.stream,
                      flush=True)
        if self.bar is not None:
            self.bar.n = done
            self.bar.set_postfix_str(note)
            self.bar.refresh()
        elif done and (now == self.t_phase or now - self.t_line >= 10.0 or done == total):
            pace = self._pace(now, done)
            print(f"rtctl tune: {phase}: {done}/{total} {note}" + (f" ({pace:.2g} s per step)" if pace else ""),
                  file=self.stream, flush=True)
            self.t_line = now
        pace = self._pace(now, done)
        if not self.estimated and self.estimate is not None and phase.startswith("search") and pace:
            self.estimated = True
            eta = self.estimate(pace)
            msg = f"rtctl tune: estimated {now - self.t0 + eta:.0f} s in all at this pace"
            if self.bar is not None:
                self.bar.write(msg, file=self.stream)
            else:
                print(msg, file=self.stream, flush=True)

    def _pace(self, now: float, done: int) -> float | None:
        """Seconds per step of the current phase since its first report (None before a second)."""
        return (now - self.t_phase) / (done - self.first_done) if done > self.first_done else None

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def estimate_for(request: TuneRequest) -> Callable[[float], float]:
    """Seconds left after the first search step, from its pace (seconds per candidate)."""
    searches = 1 if request.lqr or not request.peer else 2

    polish = POLISH_CANDIDATE * request.polish_budget * searches if request.polish else 0
    polish += REST_CANDIDATE * request.rest_budget * searches if request.rest_stage else 0
    # --reach, for each design: the axis search, at least one chain stage's (as many candidates
    # each) and the comparison of the design with the chain (about one certificate's regions)
    reach = (REACH_SEARCHES * request.budget + CERTIFICATE_CANDIDATES) * searches if request.reach else 0

    def eta(pace: float) -> float:
        return pace * (searches * request.budget + CERTIFICATE_CANDIDATES * searches + polish + reach)

    return eta


# Measured on the cart-pole (rtctl tune cartpole [--reach], 0.052 s per candidate): a digital
# certificate with its 32 rest runs takes 9-10 s.
CERTIFICATE_CANDIDATES = 180  # a certificate costs about as much as this many search candidates
POLISH_CANDIDATE = 13         # and a polish's candidate as this many (0.65 s against 0.05 s)
REST_CANDIDATE = 17          # a rest stage's candidate (with its two sets held: 0.86 s)
REACH_SEARCHES = 2            # --reach: the axis law and one stage in front (a chain may add more)
