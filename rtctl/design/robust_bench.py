"""``rtctl bench dask``: the parameter box in this process against a Dask cluster of one and
of two workers, each time and its ratio to the in-process run of the same box, the same
run, and whether the figures are the same."""

from __future__ import annotations

import time
from typing import Any, Callable

import plants

from ..controller.gains import load_controller
from .robust import ParameterBox, default_parameter_box, robust_certificate

# Two parameters of the default box: 4 corners, with the nominal and the samples
BENCH_PARAMETERS = ("M", "b")


def run_dask_bench(samples: int = 3, workers: tuple[int, ...] = (1, 2),
                   progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    from dask.distributed import LocalCluster

    plant = plants.get("cartpole")
    kind, gains = load_controller("tuned-lqr", plant)
    box = ParameterBox(tuple(r for r in default_parameter_box(plant).ranges if r[0] in BENCH_PARAMETERS))
    controllers = [("LQR", kind, gains)]
    # once untimed: the kernel's compiled code loaded, as every worker does the first time
    robust_certificate(plant, controllers, box, samples=0)
    rows = []

    def timed(label: str, dask: str | None) -> dict[str, Any]:
        if progress:
            progress(label)
        t0 = time.perf_counter()
        result = robust_certificate(plant, controllers, box, samples=samples, dask=dask)
        return {"where": label, "seconds": time.perf_counter() - t0, "figures": result["per_vector"]}

    base = timed("this process", None)
    rows.append(base)
    for n in workers:
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
            rows.append(timed(f"Dask, {n} worker{'s' if n > 1 else ''}", cluster.scheduler_address))
    vectors = len(base["figures"])
    return {"plant": plant.name, "controller": "the shipped LQR peer", "box": box.describe(plant),
            "vectors": vectors,
            "rows": [{"where": r["where"], "seconds": round(r["seconds"], 2),
                      "ratio_to_this_process": round(r["seconds"] / base["seconds"], 3),
                      "same_figures": r["figures"] == base["figures"]} for r in rows]}


def format_dask_bench(result: dict[str, Any]) -> str:
    lines = [f"{result['plant']}, {result['controller']}: {result['vectors']} parameter vectors of "
             f"{result['box']}",
             f"{'where':24s}{'seconds':>10s}{'x this process':>16s}  same figures"]
    for r in result["rows"]:
        lines.append(f"{r['where']:24s}{r['seconds']:10.2f}{r['ratio_to_this_process']:16.3f}  "
                     f"{'yes' if r['same_figures'] else 'NO'}")
    return "\n".join(lines)
