"""``rtctl bench kernel``: cost of one control-kernel call from a Python loop;
``rtctl bench startup``: how long ``rtctl sim PLANT`` takes cold and warm.

For each plant it times, in the same run, (1) the compiled kernel through its
entry point (the way the runtime loop calls it), (2) the same kernel through the
Numba dispatcher, and (3) the baseline: the same law evaluated by a
sympy-``lambdify`` numpy function, and prints the ratio baseline / kernel.
Figures are medians over repeats, so a noisy shared machine moves them little;
they are printed, never asserted.

The start-up benchmark runs ``rtctl sim PLANT`` in fresh processes as a user
meets it: first with empty caches (``RTCTL_CACHE_DIR`` and ``NUMBA_CACHE_DIR``
pointing at new directories: the law is derived with sympy and compiled by
Numba, as on a fresh clone), then again with those caches filled, and prints the
wall times beside the machine's load and the steal time over the runs (a shared
VM's neighbours move these figures by seconds).
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

import plants

from .controller.gains import Gains
from .controller.kernel import Kernel, load_kernel


def _ns_per_call(fn: Callable[[], Any], calls: int, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter_ns() - t0) / calls)
    return statistics.median(samples)


def lambdify_law(kernel: Kernel) -> Callable[[np.ndarray], np.ndarray]:
    """The baseline: the same law as a sympy-lambdify numpy function of the buffer."""
    import sympy as sp

    from .controller.backstepping import derive_law

    plant = kernel.plant
    law = derive_law(plant)
    s = law.symbols
    numeric = {s.params[k]: v for k, v in zip(plant.params, kernel.params)}
    K1 = [e for e in s.K1 if isinstance(e, sp.Symbol)]
    K2 = [e for e in s.K2 if isinstance(e, sp.Symbol)]
    args = list(s.q) + list(s.p) + list(s.chi) + list(s.ref) + K1 + K2 + [s.c1, s.c2, s.lam, s.gam] \
        + list(s.sat) + list(s.hsat)
    exprs = [e.xreplace(numeric) for e in (law.psi, law.rhs, law.input_offset, law.input_gain)]
    f = sp.lambdify(args, exprs, modules="numpy")
    L = kernel.layout

    def evaluate(buf: np.ndarray) -> np.ndarray:
        values = np.concatenate([buf[L.slice("x")], buf[L.slice("chi")], buf[L.slice("ref")],
                                 buf[L.slice("K1")], buf[L.slice("K2")], buf[L.offset("c1"):L.offset("gam") + 1],
                                 buf[L.slice("sat")], buf[L.slice("hsat")]])
        psi, rhs, off, gain = (np.asarray(v, dtype=float) for v in f(*values))
        u = np.linalg.solve(psi, rhs.reshape(-1))
        return off.reshape(-1) + gain @ u

    return evaluate


def bench_plant(name: str, calls: int = 20000, repeats: int = 7, baseline_calls: int = 2000) -> dict[str, Any]:
    plant = plants.get(name)
    kernel = load_kernel(plant)
    buf = kernel.new_buffer(Gains.book(plant), input_limit=plant.input_limit)
    rng = np.random.default_rng(0)
    buf[kernel.layout.slice("x")] = rng.normal(0.0, 0.01, 2 * plant.n)
    buf[kernel.layout.offset("dt")] = 0.0  # keep chi fixed: every call does the same work
    entry = kernel.fast_step()
    dispatcher = kernel.step
    entry(buf)
    dispatcher(buf)
    baseline = lambdify_law(kernel)
    baseline(buf)
    fast = _ns_per_call(lambda: entry(buf), calls, repeats)
    via_dispatcher = _ns_per_call(lambda: dispatcher(buf), calls, repeats)
    lam = _ns_per_call(lambda: baseline(buf), baseline_calls, max(3, repeats // 2))
    return {"plant": name, "kernel_ns": fast, "dispatcher_ns": via_dispatcher, "lambdify_ns": lam,
            "speedup_vs_lambdify": lam / fast}


def startup_seconds(name: str = "cartpole") -> float:
    """Wall time for a fresh process to import and be ready to call a cached kernel."""
    load_kernel(plants.get(name))  # make sure it is cached
    return _ready_seconds(name, dict(os.environ))


def run_kernel_bench(names: Sequence[str], calls: int = 20000, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    rows = []
    for name in names:
        if progress:
            progress(name)
        rows.append(bench_plant(name, calls=calls))
    return {"rows": rows, "startup_s_cached_cartpole": startup_seconds("cartpole") if "cartpole" in names else None,
            "targets": {"cartpole_kernel_ns_max": 300, "speedup_vs_lambdify_min": 20}}


def format_kernel_bench(result: dict[str, Any]) -> str:
    lines = [f"{'plant':<12} {'kernel ns':>10} {'dispatcher ns':>14} {'lambdify ns':>12} {'lambdify/kernel':>16}"]
    for r in result["rows"]:
        lines.append(f"{r['plant']:<12} {r['kernel_ns']:>10.0f} {r['dispatcher_ns']:>14.0f} {r['lambdify_ns']:>12.0f} {r['speedup_vs_lambdify']:>15.1f}x")
    if result.get("startup_s_cached_cartpole") is not None:
        lines.append(f"fresh process ready with the cached cart-pole kernel (no sympy): {result['startup_s_cached_cartpole']:.2f} s")
    t = result["targets"]
    lines.append(f"targets: cart-pole <= {t['cartpole_kernel_ns_max']} ns per call, >= {t['speedup_vs_lambdify_min']}x the lambdify baseline")
    return "\n".join(lines)


def _cpu_times() -> tuple[int, int]:
    """(total, steal) jiffies of all CPUs from /proc/stat; (0, 0) where there is none."""
    try:
        with open("/proc/stat") as fh:
            fields = [int(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return sum(fields[:8]), fields[7] if len(fields) > 7 else 0


def _timed_run(argv: Sequence[str], env: dict[str, str]) -> tuple[float, int, str]:
    t0 = time.perf_counter()
    out = subprocess.run(argv, env=env, capture_output=True, text=True)
    return time.perf_counter() - t0, out.returncode, out.stderr


def startup_bench_plant(name: str, repeats: int = 3) -> dict[str, Any]:
    """Cold and warm wall time of ``rtctl sim NAME`` in fresh processes (own, empty caches)."""
    argv = [sys.executable, "-m", "rtctl.cli", "sim", name]
    root = tempfile.mkdtemp(prefix="rtctl-bench-startup-")
    env = {**os.environ, "RTCTL_CACHE_DIR": os.path.join(root, "rtctl"), "NUMBA_CACHE_DIR": os.path.join(root, "numba")}
    try:
        cold, rc, err = _timed_run(argv, env)
        if rc not in (0, 1):  # 1: the run did not converge, which is not the benchmark's business
            last = (err.strip().splitlines() or ["no message"])[-1]
            raise RuntimeError(f"rtctl sim {name} failed (exit {rc}): {last}")
        warm = [_timed_run(argv, env)[0] for _ in range(max(1, repeats))]
        ready = _ready_seconds(name, env)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {"plant": name, "command": f"rtctl sim {name}", "cold_s": cold, "warm_s": warm,
            "warm_median_s": statistics.median(warm), "ready_s": ready}


def _ready_seconds(name: str, env: dict[str, str]) -> float:
    """A fresh process importing and calling the cached kernel once (what a daemon start waits for)."""
    code = (
        "import time; t0 = time.perf_counter()\n"
        "import plants; from rtctl.controller.kernel import load_kernel; from rtctl.controller.gains import Gains\n"
        f"p = plants.get({name!r}); k = load_kernel(p); b = k.new_buffer(Gains.book(p)); k.fast_step()(b)\n"
        "import sys; assert 'sympy' not in sys.modules, 'sympy was imported'\n"
        "print(time.perf_counter() - t0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def _median_seconds(argv: Sequence[str], repeats: int) -> float:
    return statistics.median(_timed_run(argv, dict(os.environ))[0] for _ in range(max(1, repeats)))


def daemon_startup(repeats: int = 3) -> dict[str, Any]:
    """The lab daemon from launch to READY=1 and to armed (``--autostart``) against the
    minimal responder on a pty, with the kernel cached (a first run warms the cache), beside
    a bare ``python -c "import numpy, numba"`` timed in the same run."""
    from .harness import DaemonProcess

    responder = subprocess.Popen([sys.executable, "-m", "rtctl.responder"], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True)
    work = Path(tempfile.mkdtemp(prefix="rtctl-bench-daemon-"))
    try:
        device = responder.stdout.readline().strip()
        config = work / "rig.toml"
        config.write_text(f'[transport]\nkind = "serial"\ninterface = "serial"\ndevice = "{device}"\n'
                          f'[telemetry]\npath = "{work / "runs"}"\n[daemon]\nsocket = "{work / "rtctl.sock"}"\n')
        ready, armed = [], []
        for attempt in range(max(1, repeats) + 1):  # the first warms the caches (not counted)
            daemon = DaemonProcess(work, config, "--autostart", "--duration", "0.2", "--no-socket",
                                   name=f"daemon{attempt}")
            r = daemon.wait_ready()
            a = daemon.wait_notification("STATUS=armed")
            daemon.wait()
            if attempt:
                ready.append(r)
                armed.append(a)
        baseline = _median_seconds([sys.executable, "-c", "import numpy, numba"], repeats)
    finally:
        responder.stdin.close()
        responder.wait(timeout=10)
        shutil.rmtree(work, ignore_errors=True)
    return {"command": "rtctl daemon --autostart (kernel cached)", "ready_s": ready, "armed_s": armed,
            "armed_median_s": statistics.median(armed), "baseline_import_numpy_numba_s": baseline,
            "armed_vs_baseline": statistics.median(armed) / baseline}


def run_startup_bench(names: Sequence[str], repeats: int = 3,
                      progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    total0, steal0 = _cpu_times()
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    rows = []
    for name in names:
        if progress:
            progress(name)
        rows.append(startup_bench_plant(name, repeats=repeats))
    if progress:
        progress("the daemon")
    daemon = daemon_startup(repeats)
    total1, steal1 = _cpu_times()
    return {"rows": rows, "daemon": daemon, "cpus": os.cpu_count(), "loadavg_1min_before": load_before,
            "steal_percent": 100.0 * (steal1 - steal0) / (total1 - total0) if total1 > total0 else None,
            "python": sys.version.split()[0]}


def format_startup_bench(result: dict[str, Any]) -> str:
    lines = [f"{'command':<22} {'cold (empty caches)':>20} {'warm median':>12} {'warm min-max':>14} {'kernel ready':>13}"]
    for r in result["rows"]:
        lines.append(f"{r['command']:<22} {r['cold_s']:>19.1f}s {r['warm_median_s']:>11.2f}s "
                     f"{min(r['warm_s']):>6.2f}-{max(r['warm_s']):.2f}s {r['ready_s']:>12.2f}s")
    d = result.get("daemon")
    if d:
        lines.append(f"{d['command']}: READY=1 after {statistics.median(d['ready_s']):.2f} s, armed after "
                     f"{d['armed_median_s']:.2f} s (median of {len(d['armed_s'])}: "
                     f"{', '.join(f'{a:.2f}' for a in d['armed_s'])}); a bare `python -c \"import numpy, numba\"` "
                     f"{d['baseline_import_numpy_numba_s']:.2f} s: ratio {d['armed_vs_baseline']:.2f}x")
    steal = result["steal_percent"]
    lines.append(f"{result['cpus']} CPUs, load {result['loadavg_1min_before']:.2f} before, steal "
                 f"{'-' if steal is None else format(steal, '.1f')}% during; Python {result['python']}. cold: a "
                 f"fresh clone's first run (Numba compiles the shipped generated source); warm: every later run; "
                 f"kernel ready: a fresh process with the cached kernel imported and called once")
    return "\n".join(lines)
