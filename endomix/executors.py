"""Where work runs: in this process, in a local process pool, or as Ray tasks.

All executors take a picklable top-level function and a list of argument tuples and return results
in input order, so the output of a build does not depend on the executor. Ray is imported only when
asked for.

``pipeline`` (local only) splits the cores between two stages of consecutive jobs instead of running
whole jobs side by side: :func:`run_pipelined` runs a ``prepare`` stage of job ``i+1`` (for SfM,
the seed matching, which fills the clip's cache) in ``workers - 1`` side processes while job ``i``
runs in this process, at most ``workers - 1`` jobs ahead. The prepare stage only warms a cache that
the job reads through, so the results are the same as a serial run.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Literal

from endomix.errors import InputError, MissingDependencyError
from endomix.progress import progress

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExecutorConfig:
    """How to run independent jobs: ``local`` with ``workers`` processes (1 = in process) or ``ray``."""

    kind: Literal["local", "ray"] = "local"
    workers: int = 1
    ray_address: str | None = None
    num_cpus_per_task: float = 1.0
    num_gpus_per_task: float = 0.0
    pipeline: bool = False

    def __post_init__(self) -> None:
        if self.kind not in ("local", "ray"):
            raise InputError(f"--executor must be local or ray, got {self.kind!r}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise InputError(f"--workers must be at least 1, got {self.workers}")
        if self.pipeline and (self.kind != "local" or self.workers < 2):
            raise InputError(f"--pipeline needs --executor local and --workers 2 or more (got {self.kind}, "
                             f"{self.workers}): one process runs the jobs, the others their next prepare stage")


def run_jobs(fn: Callable[..., Any], jobs: Sequence[tuple], cfg: ExecutorConfig, desc: str = "jobs") -> list[Any]:
    """Run ``fn(*job)`` for every job; results come back in job order."""
    if not jobs:
        return []
    if cfg.kind == "ray":
        return _run_ray(fn, jobs, cfg, desc)
    if cfg.workers <= 1 or len(jobs) == 1:
        return [fn(*job) for job in progress(jobs, desc=desc, total=len(jobs))]
    results: list[Any] = [None] * len(jobs)
    with ProcessPoolExecutor(max_workers=cfg.workers) as pool:
        futures = {pool.submit(fn, *job): i for i, job in enumerate(jobs)}
        for fut in progress(as_completed(futures), desc=desc, total=len(jobs)):
            results[futures[fut]] = fut.result()
    return results


def run_pipelined(prepare: Callable[..., Any], prepare_jobs: Sequence[tuple], fn: Callable[..., Any],
                  jobs: Sequence[tuple], cfg: ExecutorConfig, desc: str = "jobs") -> list[Any]:
    """Run ``fn(*jobs[i])`` in this process, in order, each after ``prepare(*prepare_jobs[i])``
    finished in one of ``cfg.workers - 1`` side processes; results come back in job order.

    At most ``cfg.workers - 1`` prepare stages run or wait beyond the job in progress, so memory
    stays bounded. ``prepare`` returns nothing that is used: a prepare stage that fails is logged
    and its job runs anyway (doing the work itself, and failing the same way if it must).
    """
    if len(prepare_jobs) != len(jobs):
        raise ValueError("one prepare job per job")
    if not jobs:
        return []
    ahead = max(1, cfg.workers - 1)
    results: list[Any] = []
    pool = ProcessPoolExecutor(max_workers=ahead)
    try:
        futures: dict[int, Any] = {}
        for i in progress(range(len(jobs)), desc=desc, total=len(jobs)):
            for j in range(len(futures), min(len(jobs), i + 1 + ahead)):
                try:
                    futures[j] = pool.submit(prepare, *prepare_jobs[j])
                except BrokenProcessPool:  # a side process died (e.g. out of memory): jobs go on alone
                    futures[j] = None
            try:
                if futures[i] is not None:
                    futures[i].result()
            except Exception as exc:  # noqa: BLE001 - the job itself redoes (or reports) the work
                log.info("prepare stage of job %d failed (%s: %s); the job does it itself", i,
                         type(exc).__name__, exc)
            results.append(fn(*jobs[i]))
    finally:
        # On an interrupt, queued prepare stages are dropped, not run first.
        pool.shutdown(wait=True, cancel_futures=True)
    return results


def _run_ray(fn: Callable[..., Any], jobs: Sequence[tuple], cfg: ExecutorConfig, desc: str) -> list[Any]:
    try:
        import ray
    except ImportError:
        raise MissingDependencyError(
            "--executor ray needs Ray: pip install 'endomix[ray]' (or use --executor local)"
        ) from None
    started_here = False
    if not ray.is_initialized():
        if cfg.ray_address:
            ray.init(address=cfg.ray_address, log_to_driver=False)
        else:
            # A private local Ray sized to what was asked for; never a shared one by accident.
            ray.init(num_cpus=max(1, cfg.workers), include_dashboard=False, log_to_driver=False)
        started_here = True
    try:
        remote = ray.remote(num_cpus=cfg.num_cpus_per_task, num_gpus=cfg.num_gpus_per_task)(fn)
        refs = [remote.remote(*job) for job in jobs]
        index = {r: i for i, r in enumerate(refs)}
        results: list[Any] = [None] * len(jobs)
        pending = list(refs)
        bar = progress(range(len(refs)), desc=desc, total=len(refs))
        it = iter(bar)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for r in done:
                results[index[r]] = ray.get(r)
                next(it, None)
        return results
    finally:
        if started_here:
            ray.shutdown()
