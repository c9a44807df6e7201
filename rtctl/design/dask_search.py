"""The tuner's populations on a Dask scheduler (``rtctl tune --dask tcp://HOST:8786``).

Each chunk of candidates the search hands over is one task: a worker builds the same
:class:`rtctl.design.evaluate.Evaluator` (the kernel, the family, the objective, sent once
per search and loaded from the worker's own compiled cache) and scores the chunk exactly as
this process would, so a search gives the same designs on the scheduler as here. The
chunks of a generation run at once; their results are taken in order, so progress shows
as each arrives.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Iterable, Iterator

import numpy as np

from .evaluate import Evaluation, Evaluator, TuneConfig


def evaluate_chunk(kernel: Any, family: Any, config: TuneConfig, reference: Evaluation | None,
                   thetas: np.ndarray) -> tuple[list[Evaluation], int]:
    """One task: the chunk's evaluations and the closed-loop runs they took."""
    ev = Evaluator(kernel, family, replace(config, dask=None), reference=reference)
    return ev.evaluate(thetas), ev.runs


class DaskChunks:
    """Chunks of candidates scored on the workers of the scheduler at ``address``."""

    def __init__(self, address: str, kernel: Any, family: Any, config: TuneConfig,
                 reference: Evaluation | None) -> None:
        from dask.distributed import Client

        self.client = Client(address)
        self.shared = [self.client.scatter(obj, broadcast=True, hash=False)
                       for obj in (kernel, family, config, reference)]
        self.runs = 0

    def results(self, chunks: Iterable[np.ndarray]) -> Iterator[list[Evaluation]]:
        futures = [self.client.submit(evaluate_chunk, *self.shared, chunk, pure=False) for chunk in chunks]
        for future in futures:
            evaluations, runs = future.result()
            self.runs += runs
            yield evaluations

    def close(self) -> None:
        self.client.close()
