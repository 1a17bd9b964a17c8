"""Batch evaluation: many episodes on one worker interface, sequential, in a process pool, or on Ray.

Every backend runs the same `run_task` function, so results are identical for the same keys whichever
runs them (tested).  Results are appended to a JSONL file as they arrive; a rerun with the same file skips
the keys already there (resume after a kill), and a failed episode is a record with its error, not a
crashed batch.  Error records are retried on a rerun (as nuPlan retries failed simulations: an error is a
crash of the code or the machine, not a result); the new record is appended and, for a key with several
records, the last one counts (`latest_results`).  libsumo runs one simulation per process, so a worker
runs its episodes one after the other; each worker uses one torch thread (two spin-waiting OpenMP
threads per worker on two cores turn a 1 s planning step into 30 s, cpu-cost-model.md).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from cosim.episode import Episode, EpisodeConfig
from cosim.results import EpisodeKey, EpisodeResult, append_result, read_results


@dataclass(frozen=True)
class Task:
    """One episode to run: its key, how to run it, and where the data is."""

    key: EpisodeKey
    config: EpisodeConfig = field(default_factory=EpisodeConfig)
    data_dir: str | None = None
    """Directory with trajectories-<slot>.txt files (None: the bundled default data)."""
    controller_options: tuple[tuple[str, object], ...] = ()
    """Keyword arguments of the controller factory, as sorted pairs (hashable, picklable)."""


def _limit_threads() -> None:
    import torch

    torch.set_num_threads(1)


def run_task(task: Task) -> EpisodeResult:
    """Run one episode in this process (the worker function of every backend)."""
    from cosim.controller_factory import build_controller
    from cosim.world import get_world

    try:
        world = get_world(task.data_dir)
        controller = build_controller(task.key, world, dict(task.controller_options))
        episode = Episode(world, task.key, controller, task.config)
    except Exception as exc:  # a bad key or missing data: a record, not a dead batch
        return EpisodeResult.failed(task.key, f"{type(exc).__name__}: {exc}")
    return episode.run()


def run_batch(
    tasks: Sequence[Task],
    *,
    backend: str = "sequential",
    workers: int = 1,
    out: str | Path | None = None,
    resume: bool = True,
    progress: bool = True,
    on_result: Callable[[EpisodeResult], None] | None = None,
    ray_address: str | None = None,
) -> list[EpisodeResult]:
    """Run `tasks`, append each result to `out` (JSONL) as it arrives; return them in task order.

    Keys must have explicit start frames for resuming to recognise them.
    """
    out = Path(out) if out is not None else None
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    previous = {}
    if out is not None and resume:
        previous = {k: r for k, r in latest_results(out).items() if r.outcome != "error"}
    todo = [t for t in tasks if t.key.id() not in previous]
    results: dict[str, EpisodeResult] = {}

    def record(result: EpisodeResult) -> None:
        results[result.key_id()] = result
        if out is not None:
            append_result(out, result)
        if on_result is not None:
            on_result(result)

    bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress, leave=False)
    for result in _execute(todo, backend, workers, ray_address):
        record(result)
        bar.update(1)
    bar.close()
    merged = {**previous, **results}
    return [merged[t.key.id()] for t in tasks if t.key.id() in merged]


def latest_results(path: str | Path) -> dict[str, EpisodeResult]:
    """The records of a results file by key id, the last record of a key winning (a retried error)."""
    return {r.key_id(): r for r in read_results(path)}


def _execute(tasks: Sequence[Task], backend: str, workers: int, ray_address: str | None) -> Iterable:
    if not tasks:
        return
    if backend == "sequential" or (backend == "process" and workers <= 1):
        _limit_threads()
        for t in tasks:
            yield run_task(t)
    elif backend == "process":
        import multiprocessing as mp

        # spawn: a fresh interpreter per worker, one libsumo each, no forked torch/OpenMP state.
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_limit_threads) as pool:
            futures = [pool.submit(run_task, t) for t in tasks]
            for f in as_completed(futures):
                yield f.result()
    elif backend == "ray":
        try:
            import ray
        except ImportError as exc:
            raise RuntimeError("the ray backend needs Ray: pip install 'i80-cosim[ray]'") from exc
        if not ray.is_initialized():
            ray.init(address=ray_address, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
        remote = ray.remote(num_cpus=1)(_ray_task)
        pending = [remote.remote(t) for t in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    else:
        raise ValueError(f"unknown backend {backend!r} (expected sequential, process or ray)")


def _ray_task(task: Task) -> EpisodeResult:
    _limit_threads()
    return run_task(task)
