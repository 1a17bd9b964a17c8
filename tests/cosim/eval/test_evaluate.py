"""Batch runner: backends agree, results are appended and a rerun resumes without redoing work."""

from __future__ import annotations

from dataclasses import asdict

import pytest

from cosim.eval.evaluate import Task, run_batch
from cosim.runtime.results import EpisodeKey, read_results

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
    from cosim.eval.evaluate import latest_results
    from cosim.runtime.results import EpisodeResult, append_result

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


def test_a_record_of_another_step_cap_is_not_reused(world, slot_dir, tmp_path):
    # Review: max_steps was not in the key, so a rerun with another --max-steps reused the old records.
    from dataclasses import replace

    from cosim.runtime.episode import EpisodeConfig

    (task,) = _tasks(world, slot_dir, n=1)
    key = replace(task.key, max_steps=None)  # as the scripts build it: the Task takes the config's cap
    short = Task(key, EpisodeConfig(max_steps=20), task.data_dir)
    longer = Task(key, EpisodeConfig(max_steps=30), task.data_dir)
    assert short.key.max_steps == 20 and short.key.id() != longer.key.id()
    out = tmp_path / "r.jsonl"
    (a,) = run_batch([short], out=out, progress=False)
    (b,) = run_batch([longer], out=out, progress=False)
    assert (a.outcome, a.steps, a.max_steps) == ("timeout", 20, 20)
    assert (b.outcome, b.steps, b.max_steps) == ("timeout", 30, 30)
    assert len(read_results(out)) == 2
    with pytest.raises(ValueError, match="max_steps 20 is not the config's 30"):
        Task(short.key, EpisodeConfig(max_steps=30))


def test_an_old_record_without_a_cap_resumes_where_it_fits(world, slot_dir, tmp_path):
    """A record from before max_steps was in the key stands for a key of any cap it ended within (the
    cap only decides when an episode times out), so committed records keep resuming."""
    import json

    from cosim.runtime.episode import EpisodeConfig
    from cosim.runtime.results import EpisodeResult

    (task,) = _tasks(world, slot_dir, n=1)
    fake = EpisodeResult.from_key(task.key, outcome="collision", success=False, collision="ahead",
                                  collision_with="7", off_road=False, steps=12, time_s=1.2, distance_m=9.0,
                                  mean_speed=7.5, cost_proximity=0.0, cost_lane=0.0, cost_offroad=0.0,
                                  ms_per_step=1.0, ms_controller=0.1, sumo_collisions=1, final_x=50.0)
    d = json.loads(fake.to_json())
    del d["max_steps"]
    out = tmp_path / "r.jsonl"
    out.write_text(json.dumps(d) + "\n")
    (r,) = run_batch([task], out=out, progress=False,
                     on_result=lambda r: (_ for _ in ()).throw(AssertionError("ran again")))
    assert r.outcome == "collision" and r.max_steps == task.config.max_steps and r.key_id() == task.key.id()
    # Under a cap below the step it crashed at, it is not the result: the episode runs.
    from dataclasses import replace

    five = Task(replace(task.key, max_steps=None), EpisodeConfig(max_steps=5), task.data_dir)
    (capped,) = run_batch([five], out=out, progress=False)
    assert (capped.outcome, capped.steps) == ("timeout", 5)


def test_a_record_that_cannot_be_written_stops_the_batch_with_one_line(world, slot_dir, tmp_path,
                                                                       full_disk, capsys):
    # Issue 16 item 1: on a full disk the episode ran, then the write failed with a traceback and the
    # result was lost.  Now: one line, exit 1, the record kept in TMPDIR.
    from cosim.eval.evaluate import main_exit

    out = full_disk
    tasks = _tasks(world, slot_dir, n=2)
    ran = []
    rc = main_exit(lambda argv: run_batch(tasks, out=out, progress=False, on_result=ran.append) and 0)
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and err.startswith("error: cannot write the record of"), err
    assert "No space left on device" in err and "kept in" in err
    (spare,) = (tmp_path / "spare").iterdir()
    assert len(read_results(spare)) == 1 and not ran  # the batch stopped at the first lost write
