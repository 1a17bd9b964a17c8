"""The pieces both training loops share (ppuu.train.common)."""

import json

import pytest
import torch

from ppuu.train.common import (
    FlagError,
    TensorBoardLogs,
    csv_append,
    csv_scalars,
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


# -- TensorBoard mirror of the CSV logs ------------------------------------------------------------


class _FakeWriter:
    """SummaryWriter's surface that TensorBoardLogs uses, recording what it is given."""

    opened: list = []

    def __init__(self, log_dir, purge_step=None):
        self.scalars = []
        _FakeWriter.opened.append((log_dir, purge_step, self.scalars))

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, step, value))

    def close(self):
        pass


def test_csv_scalars_skips_the_step_and_text_and_opens_json():
    header = ["step", "phase", "loss", "extra"]
    row = [3, "latent", "0.25", json.dumps({"closed_loop_success": 0.5, "note": "x", "n": 2})]
    assert list(csv_scalars(header, row)) == [("loss", 0.25), ("closed_loop_success", 0.5), ("n", 2.0)]
    assert list(csv_scalars(["step", "loss"], [0, "nan"]))[0][0] == "loss"


def test_tensorboard_logs_mirror_rows_and_resume_like_the_csvs(tmp_path, monkeypatch):
    from ppuu.train import common

    monkeypatch.setattr(common, "summary_writer_class", lambda: _FakeWriter)
    _FakeWriter.opened = []
    run, tb = tmp_path / "run", tmp_path / "tb"
    csv_append(tmp_path / "log.csv", ["step", "loss"], [0, 1.0])  # no mirror open: nothing recorded
    with TensorBoardLogs(run, tb):
        prepare_logs(run, None)
        for k in range(6):
            csv_append(run / "log.csv", ["step", "phase", "loss"], [k, "deterministic", k * 0.5])
        csv_append(run / "val.csv", ["step", "cost"], [4, 2.0])
    with TensorBoardLogs(run, tb):
        prepare_logs(run, 4)  # resumed at 4: TensorBoard hides steps >= 4, val.csv's row 4 is written again
        csv_append(run / "log.csv", ["step", "phase", "loss"], [4, "latent", 9.0])
    (d1, p1, s1), (d2, p2, s2) = _FakeWriter.opened
    assert d1 == d2 == str(tb) and (p1, p2) == (0, 4)
    assert s1 == [("train/loss", k, k * 0.5) for k in range(6)] + [("val/cost", 4, 2.0)]
    assert s2 == [("val/cost", 4, 2.0), ("train/loss", 4, 9.0)]
    assert not common._TENSORBOARD
    with TensorBoardLogs(run, None):  # no directory: nothing opens
        prepare_logs(run, None)
    assert len(_FakeWriter.opened) == 2


@pytest.mark.parametrize("command,flags", [
    ("train_forward_model", ["--model", "cfm"]),
    ("train_policy", ["--method", "cfm-pl", "--fm", "cfm-cpu"]),  # refused before the model is read
])
def test_tensorboard_flag_fails_in_one_line_without_the_package(tmp_path, monkeypatch, capsys, command,
                                                                flags):
    import importlib
    import sys

    main = importlib.import_module(f"cosim.cli.{command}").main
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import raises ImportError
    rc = main([*flags, "--preset", "tiny", "--synthetic", "--quiet", "--out", str(tmp_path / "run"),
               "--tensorboard", str(tmp_path / "tb")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "tensorboard" in err and "pip install" in err
    assert not (tmp_path / "run").exists()


def test_tensorboard_leaves_logs_and_checkpoints_bit_identical(tmp_path):
    pytest.importorskip("tensorboard")
    import csv
    import dataclasses

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from ppuu.models import model_config, train_config
    from ppuu.train.forward import SyntheticSource, train_forward_model

    torch.set_num_threads(1)
    tcfg = dataclasses.replace(train_config("tiny"), deterministic_steps=6, latent_steps=6, val_every=4)

    def train(out, stop_after=None):
        return train_forward_model(model_config("tiny", "cfm-km"), tcfg, SyntheticSource(3), out, seed=3,
                                   progress=False, stop_after=stop_after)

    def rows(path):  # the log without its last column, the wall-clock seconds
        with open(path, newline="") as f:
            return [r[:-1] for r in csv.reader(f)]

    a, b = tmp_path / "plain", tmp_path / "tb-run"
    train(a, stop_after=4)  # paused at the step-4 checkpoint ...
    train(a)  # ... and resumed
    with TensorBoardLogs(b, tmp_path / "tb"):
        train(b, stop_after=4)
    with TensorBoardLogs(b, tmp_path / "tb"):
        train(b)
    assert rows(a / "log.csv") == rows(b / "log.csv")
    assert (a / "val.csv").read_bytes() == (b / "val.csv").read_bytes()
    for name in ("model.safetensors", "last.safetensors", "train_state.safetensors"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    assert [e.step for e in events.Scalars("train/loss")] == list(range(12))
    # (val.csv holds validation 4 twice, as any paused run's: once in the loop, once at the pause.)
    assert sorted({e.step for e in events.Scalars("val/vehicle_mse")}) == [4, 8, 12]
    with open(a / "log.csv", newline="") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    assert [e.value for e in events.Scalars("train/loss")] == pytest.approx(losses, rel=1e-6)
