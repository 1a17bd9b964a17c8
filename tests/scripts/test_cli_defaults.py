"""A flag's default is its dataclass's default: where a command repeats one (to keep `--help` free of
torch, whose modules declare the dataclasses), this catches the two drifting apart (issue 17 item 5)."""

from __future__ import annotations

import dataclasses


def test_make_dataset_defaults_are_the_build_configs():
    from cosim.cli.make_dataset import parse_args
    from cosim.learn.dataset_build import BuildConfig

    cfg = BuildConfig(slots=("0500-0515",), out="x")
    ep = parse_args(["episodes", "--out", "x"])
    assert (ep.min_frames, ep.split_seed, ep.frames) == (cfg.min_frames, cfg.split_seed, cfg.store_frames)
    te = parse_args(["test-egos"])
    assert (te.min_frames, te.split_seed, te.minutes, te.seed) == (
        cfg.min_frames, cfg.split_seed, cfg.record_minutes, cfg.record_seed)


def test_train_policy_closed_loop_defaults_are_the_validators():
    from cosim.cli.train_policy import build_parser
    from cosim.learn.closed_loop import ClosedLoopConfig

    args = build_parser().parse_args(["--method", "cfm-km-pl", "--fm", "cfm-km-cpu", "--synthetic",
                                      "--out", "x"])
    c = ClosedLoopConfig()
    assert (args.closed_loop_every, args.closed_loop_steps, args.closed_loop_protocol) == (
        c.every, c.max_steps, c.protocol)


def test_dagger_flags_are_the_round_configs_fields():
    from cosim.cli.dagger import build_parser
    from cosim.learn.dagger import DaggerConfig

    args = vars(build_parser().parse_args(["--out", "x"]))
    want = dataclasses.asdict(DaggerConfig())
    assert {k: args[k] for k in want} == want
