"""The pieces both training loops share (ppuu.train.common)."""

import json

import pytest
import torch

from ppuu.train.common import (
    FlagError,
    csv_append,
    end_run,
    optimizer_tensors,
    prepare_logs,
    restore_optimizer,
    stop_reason,
    training_device,
)


def test_stop_reason_pauses_before_the_budget_and_only_after_stop_after_steps():
    assert stop_reason(5, 2, 3, elapsed=0.0, budget_s=None) == "paused"
    assert stop_reason(4, 2, 3, elapsed=0.0, budget_s=None) is None
    assert stop_reason(4, 2, None, elapsed=60.0, budget_s=60.0) == "time budget"
    assert stop_reason(4, 2, None, elapsed=59.9, budget_s=60.0) is None
    assert stop_reason(5, 2, 3, elapsed=60.0, budget_s=60.0) == "paused"  # a pause is not the end


def test_prepare_logs_keeps_what_the_checkpoint_had(tmp_path):
    for k in range(6):
        csv_append(tmp_path / "log.csv", ["step", "loss"], [k, k * 0.5])
    for k in (2, 4, 6):
        csv_append(tmp_path / "val.csv", ["step", "cost"], [k, 1.0])
    prepare_logs(tmp_path, 4)  # resumed at step 4: steps 0-3 were done, validation 4 was written
    def first_column(name):
        return [r.split(",")[0] for r in (tmp_path / name).read_text().split()]

    assert first_column("log.csv") == ["step", "0", "1", "2", "3"]
    assert first_column("val.csv") == ["step", "2", "4"]
    prepare_logs(tmp_path, None)
    assert not (tmp_path / "log.csv").exists() and not (tmp_path / "val.csv").exists()


def test_optimizer_state_round_trips():
    w = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    opt = torch.optim.Adam([w], lr=0.1)
    for _ in range(3):
        opt.zero_grad()
        (w**2).sum().backward()
        opt.step()
    tensors, groups = optimizer_tensors(opt)
    tensors = {k: v.clone() for k, v in tensors.items()}  # as saved to disk: not the live moments
    w2 = torch.nn.Parameter(w.detach().clone())
    opt2 = torch.optim.Adam([w2], lr=0.5)
    restore_optimizer(opt2, tensors, json.loads(json.dumps(groups)))
    for o, p in ((opt, w), (opt2, w2)):
        o.zero_grad()
        (p**2).sum().backward()
        o.step()
    assert torch.equal(w, w2)


def test_training_device_names_the_bad_flag():
    with pytest.raises(FlagError, match="--minutes"):
        training_device("cpu", 1, 0.0)
    with pytest.raises(FlagError, match="--threads"):
        training_device("cpu", 0, None)
    if not torch.cuda.is_available():
        with pytest.raises(FlagError, match="--device cuda"):
            training_device("cuda", 1, None)
    threads = torch.get_num_threads()
    try:
        assert training_device("cpu", 1, 5.0) == "cpu"
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)


def test_end_run_saves_the_model_only_when_the_run_ends(tmp_path):
    calls = []

    def validate_and_save(final):
        calls.append(final)
        return {"cost": 1.5}

    class Batches:
        closed = False

        def close(self):
            self.closed = True

    b = Batches()
    assert end_run(b, tmp_path, "paused", validate_and_save, {"steps": 3}) == {"cost": 1.5}
    assert b.closed and calls == [False] and not (tmp_path / "summary.json").exists()
    end_run(Batches(), tmp_path, "time budget", validate_and_save, {"steps": 7})
    assert calls == [False, True]
    assert json.loads((tmp_path / "summary.json").read_text()) == {"steps": 7, "stopped_by": "time budget",
                                                                   "val": {"cost": 1.5}}
    end_run(iter([]), tmp_path, None, validate_and_save, {"steps": 9})
    assert json.loads((tmp_path / "summary.json").read_text())["stopped_by"] == "steps"
