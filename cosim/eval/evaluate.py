"""Batch evaluation: many episodes on one worker interface, sequential, in a process pool, or on Ray.

Every backend runs the same `run_task` function, so results are identical for the same keys whichever
runs them (tested).  Results are appended to a JSONL file as they arrive; a rerun with the same file skips
the keys already there (resume after a kill), and a failed episode is a record with its error, not a
crashed batch.  Error records are retried on a rerun (as nuPlan retries failed simulations: an error is a
crash of the code or the machine, not a result); the new record is appended and, for a key with several
records, the last one counts (`latest_results`).  libsumo runs one simulation per process, so a worker
runs its episodes one after the other; each worker uses one torch thread (two spin-waiting OpenMP
threads per worker on two cores turn a 1 s planning step into 30 s, cpu-cost-model.md).

A batch with a results file holds its lock (`cosim.runtime.results.results_lock`) from reading it to its last
record: a second batch on the same file waits, then runs only what is still missing.  Pool workers die
with their parent, however it ends (PR_SET_PDEATHSIG on Linux; kill -9 included), so no orphan finishes
episodes whose results nobody records.  SIGINT (and SIGTERM, for the process pool) stops the pool and
raises `BatchInterrupted`; `main_exit` turns it into one line and exit 128 + the signal.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Generator, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path

from tqdm import tqdm

from cosim.errors import EXIT_EPISODE_FAILED, EXIT_INTERRUPTED, InputError
from cosim.runtime.episode import Episode, EpisodeConfig
from cosim.runtime.results import (
    EpisodeKey,
    EpisodeResult,
    ResultsWriteError,
    read_results,
    results_lock,
    save_result,
    with_caps,
)


@dataclass(frozen=True)
class Task:
    """One episode to run: its key, how to run it, and where the data is."""

    key: EpisodeKey
    config: EpisodeConfig = field(default_factory=EpisodeConfig)
    data_dir: str | None = None
    """Directory with trajectories-<slot>.txt files (None: the bundled default data)."""
    controller_options: tuple[tuple[str, object], ...] = ()
    """Keyword arguments of the controller factory, as sorted pairs (hashable, picklable)."""

    def __post_init__(self) -> None:
        # The step cap is part of the key (a result of another cap is another result): a key without
        # one takes the config's, and a key that names another cap than the config runs is refused.
        if self.key.max_steps is None:
            object.__setattr__(self, "key", replace(self.key, max_steps=self.config.max_steps))
        elif self.key.max_steps != self.config.max_steps:
            raise ValueError(f"episode key {self.key.id()}: max_steps {self.key.max_steps} is not the "
                             f"config's {self.config.max_steps}")


class BatchInterrupted(KeyboardInterrupt):
    """A batch stopped by SIGINT (or SIGTERM): its pool is gone, the records so far are in the file.
    A KeyboardInterrupt, so code that does not know it still stops as on Ctrl-C."""

    def __init__(self, done: int, total: int, out: str | Path | None, signum: int = signal.SIGINT) -> None:
        super().__init__(done, total, out, signum)
        self.done, self.total, self.out, self.signum = done, total, out, signum

    def __str__(self) -> str:
        where = f", records in {self.out}" if self.out is not None else " (no --out: nothing kept)"
        return f"interrupted: {self.done} of {self.total} episodes done{where}"


class _Terminated(KeyboardInterrupt):
    """Raised by the SIGTERM handler of a pool batch, so that the pool is stopped as on Ctrl-C."""


def main_exit(main: Callable[..., int], argv=None) -> int:
    """`main(argv)`'s exit status, with an interrupt as one line on stderr and 128 + the signal
    (EXIT_INTERRUPTED, 130, for SIGINT) instead of a traceback, and a record that could not be written
    as one line and EXIT_EPISODE_FAILED (the command-line entry of the scripts that run batches)."""
    try:
        return main(argv)
    except BatchInterrupted as exc:
        print(exc, file=sys.stderr, flush=True)
        return 128 + int(exc.signum)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    except ResultsWriteError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return EXIT_EPISODE_FAILED


def _limit_threads() -> None:
    import torch

    torch.set_num_threads(1)


PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal this process gets when the thread that created it exits."""


def _init_worker(parent: int) -> None:
    """Pool worker setup: die with the parent (SIGKILL on its death, Linux; a worker whose parent
    has already gone exits at once), leave SIGINT to the parent (Ctrl-C reaches the whole process group;
    the parent stops the pool, and a traceback per worker says nothing), one torch thread."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
        if os.getppid() != parent:  # the parent died before the signal was armed: nobody will record
            os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _limit_threads()


def run_task(task: Task, on_step: Callable[[int, int | None], None] | None = None) -> EpisodeResult:
    """Run one episode in this process (the worker function of every backend); on_step: see
    `Episode.run`."""
    from cosim.runtime.controller_factory import build_controller
    from cosim.runtime.world import get_world

    try:
        world = get_world(task.data_dir)
        controller = build_controller(task.key, world, dict(task.controller_options))
        episode = Episode(world, task.key, controller, task.config)
    except Exception as exc:  # a bad key or missing data: a record, not a dead batch
        return EpisodeResult.failed(task.key, f"{type(exc).__name__}: {exc}")
    return episode.run(on_step)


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

    Keys must have explicit start frames (a record holds the frame it resolved to, so a key without one
    would match neither its record nor a resume): InputError naming the vehicle and slot of the first
    key without one, before anything runs.  With `out`, the batch holds the file's lock throughout (a
    second batch on it waits, then resumes).  Raises BatchInterrupted on SIGINT (and on SIGTERM with the
    process backend, whose workers are stopped first), and ResultsWriteError if a record cannot be
    appended (the batch stops; the message says where the record was kept).
    """
    for t in tasks:
        if t.key.start_frame is None:
            raise InputError(f"episode key of vehicle {t.key.vehicle_id} in slot {t.key.slot}: no start "
                             f"frame (run_batch needs one: e.g. world.log(slot).track(vehicle).frames[0])")
    out = Path(out) if out is not None else None
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    results: dict[str, EpisodeResult] = {}
    previous: dict[str, EpisodeResult] = {}
    with results_lock(out) if out is not None else nullcontext():
        if out is not None and resume:
            latest = latest_results(out, [t.key for t in tasks])
            previous = {t.key.id(): latest[t.key.id()] for t in tasks
                        if t.key.id() in latest and latest[t.key.id()].outcome != "error"}
        todo = [t for t in tasks if t.key.id() not in previous]

        def record(result: EpisodeResult) -> None:
            results[result.key_id()] = result
            if out is not None:
                save_result(out, result)
            if on_result is not None:
                on_result(result)

        bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress, leave=False)
        # In this process (sequential), the bar also shows the running episode's step, refreshed at most
        # once a second: a planner episode can take an hour, and '0/1' says nothing meanwhile.
        on_step = step_postfix(bar) if progress and not bar.disable else None
        stream = _execute(todo, backend, workers, ray_address, on_step)
        try:
            for result in stream:
                record(result)
                bar.update(1)
                bar.set_postfix_str("")
        except KeyboardInterrupt as exc:
            signum = signal.SIGTERM if isinstance(exc, _Terminated) else signal.SIGINT
            raise BatchInterrupted(len(previous) + len(results), len(tasks), out, signum) from None
        finally:
            stream.close()  # a pool still running (a failed write, an interrupt) is stopped, not awaited
            bar.close()
    merged = {**previous, **results}
    return [merged[t.key.id()] for t in tasks if t.key.id() in merged]


def latest_results(path: str | Path, keys: Iterable[EpisodeKey] = ()) -> dict[str, EpisodeResult]:
    """The records of a results file by key id, the last record of a key winning (a retried error);
    with `keys`, also the records from before the step cap was in the key that stand for them
    (`cosim.runtime.results.with_caps`)."""
    return with_caps({r.key_id(): r for r in read_results(path)}, keys)


def step_postfix(bar, every_s: float = 1.0) -> Callable[[int, int | None], None]:
    """An `Episode.run` on_step that writes 'step N/CAP' after `bar`, at most every `every_s` seconds."""
    last = [0.0]

    def on_step(step: int, cap: int | None) -> None:
        now = time.monotonic()
        if now - last[0] >= every_s:
            last[0] = now
            bar.set_postfix_str(f"episode step {step}/{cap if cap is not None else '?'}")

    return on_step


def _execute(tasks: Sequence[Task], backend: str, workers: int, ray_address: str | None,
             on_step: Callable[[int, int | None], None] | None = None
             ) -> Generator[EpisodeResult, None, None]:
    if not tasks:
        return
    if backend == "sequential" or (backend == "process" and workers <= 1):
        _limit_threads()
        for t in tasks:
            yield run_task(t, on_step)
    elif backend == "process":
        import multiprocessing as mp

        # spawn: a fresh interpreter per worker, one libsumo each, no forked torch/OpenMP state.
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                   initializer=_init_worker, initargs=(os.getpid(),))
        with _sigterm_interrupts():
            try:
                futures = [pool.submit(run_task, t) for t in tasks]
                for f in as_completed(futures):
                    yield f.result()
            except BaseException:  # an interrupt, a failed write, the consumer gone: stop, do not wait
                _stop_pool(pool)
                raise
            pool.shutdown(wait=True)
    elif backend == "ray":
        try:
            import ray
        except ImportError as exc:
            from cosim.runtime.specs import RAY_INSTALL

            raise RuntimeError(f"the ray backend needs Ray: {RAY_INSTALL}") from exc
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


@contextmanager
def _sigterm_interrupts():
    """While a pool runs, SIGTERM raises _Terminated in the main thread (so the pool is stopped and
    the batch ends as on Ctrl-C) instead of killing the parent alone; elsewhere (another thread, where
    no handler can be set) nothing changes, and the workers still die with the process."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminate(signum, frame):
        raise _Terminated()

    before = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop `pool` now: its workers terminated (killed if they linger), queued episodes cancelled, with
    SIGINT held off meanwhile (a second Ctrl-C must not leave workers behind)."""
    main = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        # ProcessPoolExecutor has no public way to stop running work before Python 3.14
        # (terminate_workers); its process table is the one handle on the workers.
        procs = list((getattr(pool, "_processes", None) or {}).values())
        manager = getattr(pool, "_executor_manager_thread", None)  # shutdown() forgets it
        for p in procs:
            p.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)
        # Let the executor's manager thread see its dead workers and close its wake-up pipe now: left to
        # run into interpreter exit, that close races the exit hook's write to the same pipe (CPython
        # 3.11's concurrent.futures; 'OSError: Bad file descriptor' printed after the one line).
        if manager is not None:
            manager.join(timeout=5)
    finally:
        if main:
            signal.signal(signal.SIGINT, before)


def _ray_task(task: Task) -> EpisodeResult:
    _limit_threads()
    return run_task(task)
