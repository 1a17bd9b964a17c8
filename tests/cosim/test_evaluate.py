"""Batch runner: backends agree, results are appended and a rerun resumes without redoing work."""

from __future__ import annotations

from dataclasses import asdict

import pytest

from cosim.evaluate import Task, run_batch
from cosim.results import EpisodeKey, read_results

SLOT = "0500-0515"
VOLATILE = {"ms_per_step", "ms_controller", "code_version"}  # the checkout may change under a run


def _tasks(world, slot_dir, n=2, controller="idm"):
    tasks = []
    for vid in world.pick_vehicles(SLOT, n):
        start = int(world.log(SLOT).track(vid).frames[0])
        tasks.append(Task(EpisodeKey(SLOT, vid, controller, "sumo", 1, start), data_dir=str(slot_dir)))
    return tasks


def _strip(r):
    d = asdict(r)
    for k in VOLATILE:
        d.pop(k)
    return d


def test_process_pool_equals_sequential_and_resumes(world, slot_dir, tmp_path):
    tasks = _tasks(world, slot_dir)
    out = tmp_path / "r.jsonl"
    seq = run_batch(tasks, backend="sequential", out=out, progress=False)
    assert len(read_results(out)) == 2
    par = run_batch(tasks, backend="process", workers=2, progress=False, resume=False)
    assert [_strip(r) for r in seq] == [_strip(r) for r in par]
    # A rerun on the same file runs nothing and returns the stored records.
    again = run_batch(tasks, backend="sequential", out=out, progress=False,
                      on_result=lambda r: (_ for _ in ()).throw(AssertionError("ran again")))
    assert [_strip(r) for r in again] == [_strip(r) for r in seq]
    assert len(read_results(out)) == 2


def test_a_torn_last_line_is_ignored_and_the_episode_rerun(world, slot_dir, tmp_path):
    tasks = _tasks(world, slot_dir, n=1)
    out = tmp_path / "r.jsonl"
    out.write_text('{"slot": "0500-0515", "vehicle_id": 1, "contr')  # killed mid-write
    res = run_batch(tasks, out=out, progress=False)
    assert len(res) == 1 and len(read_results(out)) == 1


def test_failed_episode_is_recorded(world, slot_dir, tmp_path):
    bad = Task(EpisodeKey(SLOT, 10**6, "idm", "replay", 0, 1), data_dir=str(slot_dir))
    res = run_batch([bad], out=tmp_path / "r.jsonl", progress=False)
    assert res[0].outcome == "error" and "not in the log" in res[0].error


@pytest.mark.slow
def test_ray_backend_equals_sequential(world, slot_dir):
    """Same keys, same records on a local Ray instance (pip install '.[ray]'; run with -m slow)."""
    pytest.importorskip("ray")
    tasks = _tasks(world, slot_dir)
    seq = run_batch(tasks, backend="sequential", progress=False)
    ray_res = run_batch(tasks, backend="ray", workers=2, progress=False)
    assert [_strip(r) for r in seq] == [_strip(r) for r in ray_res]


def test_error_records_are_retried_on_rerun(world, slot_dir, tmp_path):
    """An error is a failure of the code or the machine, not a result: a rerun retries it (as nuPlan
    does) and the new record, appended, is the one that counts."""
    from cosim.evaluate import latest_results
    from cosim.results import EpisodeResult, append_result

    (task,) = _tasks(world, slot_dir, n=1)
    out = tmp_path / "r.jsonl"
    append_result(out, EpisodeResult.failed(task.key, "RuntimeError: the machine went away"))
    res = run_batch([task], out=out, progress=False)
    assert res[0].outcome != "error"
    assert len(read_results(out)) == 2
    (latest,) = latest_results(out).values()
    assert latest.outcome == res[0].outcome
    # A finished record is not retried.
    again = run_batch([task], out=out, progress=False,
                      on_result=lambda r: (_ for _ in ()).throw(AssertionError("ran again")))
    assert again[0].outcome == res[0].outcome and len(read_results(out)) == 2
