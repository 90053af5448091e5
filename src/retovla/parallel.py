"""Evaluation batches in worker processes: each worker builds the suite once, loads a policy when a batch of a
new one reaches it (keeping the last), and runs the batches it is handed; the parent puts their episodes back
in grid order.

One `EvalPool` serves any number of evaluations of one suite one after another (the main job's test and
validation runs of every checkpoint), so the workers' start (spawn, imports, the suite's envs: several seconds
each) is paid once per job, not once per evaluation. Workers are spawned (not forked: torch and the simulators'
GL contexts do not survive a fork) and split the cores between them (`torch.set_num_threads`).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from .suites import get_suite

_WORKER: dict = {}


def _start(recipe: tuple, threads: int) -> None:
    import torch  # heavy: the parent loads this module without it

    torch.set_num_threads(threads)
    _WORKER.update(suite=get_suite(*recipe), source=None, stack=contextlib.ExitStack())


def _policy(source) -> tuple:
    """(policy, preprocessor, postprocessor) of `source`, loaded when it is not the one held."""
    if _WORKER["source"] != source:
        _WORKER["stack"].close()
        _WORKER["policy"] = _WORKER["stack"].enter_context(source.open(_WORKER["suite"]))
        _WORKER["source"] = source
    return _WORKER["policy"]


def _rollouts(source, batch, run) -> list[dict]:
    return _WORKER["suite"].rollouts(*_policy(source), batch, run)


def _protocol(source, run) -> dict:
    return _WORKER["suite"].protocol(_policy(source)[0], run)


class EvalPool:
    """`workers` spawned processes evaluating batches of one suite, for as many evaluations as are asked of it."""

    def __init__(self, suite, workers: int) -> None:
        self.suite, self.workers, self._executor = suite, workers, None

    def __enter__(self) -> EvalPool:
        return self

    def __exit__(self, *exc) -> None:
        if self._executor is not None:
            self._executor.shutdown(cancel_futures=True)

    @property
    def _pool(self) -> ProcessPoolExecutor:
        """The processes, started at the first evaluation (a job whose evaluations are all reused starts none)."""
        if self._executor is None:
            threads, context = max(1, default_workers() // self.workers), multiprocessing.get_context("spawn")
            initargs = (self.suite.recipe(), threads)
            self._executor = ProcessPoolExecutor(self.workers, context, initializer=_start, initargs=initargs)
        return self._executor

    def evaluate(self, source, run, batches: list) -> dict:
        """`suite.evaluate` of `batches` with `source`'s policy; the same records as the serial run."""
        from tqdm import tqdm  # 0.2 s: loaded when an evaluation runs, not with `checkpoint_evaluation`

        started = time.perf_counter()
        protocol = self._pool.submit(_protocol, source, run)
        futures = {self._pool.submit(_rollouts, source, batch, run): i for i, batch in enumerate(batches)}
        done: dict[int, list] = {}
        bar = tqdm(as_completed(futures), run.progress, len(futures), unit="batch", disable=run.progress is None)
        try:
            for future in bar:
                done[futures[future]] = future.result()
            protocol = protocol.result()
        except BrokenProcessPool as err:
            raise RuntimeError(
                f"an evaluation worker died ({err}); its traceback is printed above. Rerun with --workers 1 to "
                "see the error in this process."
            ) from None
        episodes = [e for i in range(len(batches)) for e in done[i]]
        return self.suite.result(episodes, protocol, time.perf_counter() - started)


def default_workers() -> int:
    """The number of cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def evaluate_in_workers(suite, source, run, batches: list, workers: int) -> dict:
    """`suite.evaluate` of `batches`, spread over `workers` processes of a pool of its own."""
    with EvalPool(suite, workers) as pool:
        return pool.evaluate(source, run, batches)
