"""DAgger in the co-simulation (issue 18 item 5): a planner teaches a policy on the states the policy
itself drives into.

A round drives `episodes` egos of the learning data's *train* split (`cosim.learn.egos.split_egos`: the
val and test egos stay unseen) through the co-simulation with a `DaggerRecorder` as the ego's
controller.  At every step the teacher (DFM-KM MPC, constant-velocity predictor, by default with the
off-road weight raised: a stateless planner of the current state) labels the state with its action,
and the recorder executes, per episode, the teacher's action with probability `beta` (round 0:
beta = 1, the teacher's own drives) or else the student policy's (later rounds: the states the student
visits, which cloning the log never shows it).  What it keeps is what a policy sees: the observation's
4-channel rasters (one new frame per step after the first window) and ego states, plus the teacher's
labels, one compressed `.npz` per episode (`ROUND/episode-NNN.npz`) and a JSONL of the episode records.
`ppuu.train.dagger.DaggerSource` turns every round so far into cloning batches (`train-policy --dagger`).

Every file is written whole or not at all (a temporary name, then a rename), so a killed round resumes
where it stopped: an episode whose file exists is not driven again.
"""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from cosim.errors import InputError

FORMAT = "i80-cosim-dagger"
VERSION = 1


@dataclass(frozen=True)
class DaggerConfig:
    """One collection round."""

    round: int = 0
    """Round number (the directory name `round-K`)."""
    beta: float = 1.0
    """Per-episode probability that the teacher drives (1: the teacher's own drives; 0: the student's)."""
    student: str = ""
    """The student policy checkpoint (a path or a shipped name, `ppuu.control.policy.policy_path`); ''
    only with beta = 1."""
    method: str = "cfm-km-pl"
    """The student's method (its checkpoint's)."""
    offroad_weight: float = 28.8
    """The teacher's C^km off-road weight (the DFM-KM MPC's default is 2.88: in dense traffic its strong
    proximity term pushes cars over the road edge, docs/interactive.md; x10 as for the logged-world
    policy)."""
    episodes: int = 30
    """Train-split egos driven (split evenly over the slots)."""
    max_steps: int = 300
    """Step cap of each episode [steps of 0.1 s]."""
    traffic: str = "replay"
    """The traffic around the ego (`--traffic`)."""
    seed: int = 0
    """Seeds the per-episode coin of beta and the SUMO seed."""

    def __post_init__(self):
        if not 0.0 <= self.beta <= 1.0:
            raise InputError(f"dagger: beta must be in [0, 1], got {self.beta}")
        if self.beta < 1.0 and not self.student:
            raise InputError("dagger: beta < 1 lets the student drive: name its checkpoint (--student)")
        if self.episodes < 1 or self.max_steps < 1 or self.round < 0 or self.offroad_weight < 0:
            raise InputError("dagger: episodes and max_steps must be >= 1, round and offroad_weight >= 0")


class DaggerRecorder:
    """The ego's controller during a round: the teacher labels every step, the episode's driver (teacher
    or student, chosen by the caller) acts, and the policy's inputs are kept.

    One agent only (the ego).  Frames: the observation's window of n_cond frames is stored once, at the
    first step, and after that only its newest frame; the window continuing by one frame is checked
    (a window that does not continue raises: the stored frames would not be what the policy saw)."""

    def __init__(self, teacher, student=None, teacher_drives: bool = True) -> None:
        if student is None and not teacher_drives:
            raise ValueError("DaggerRecorder: without a student the teacher must drive")
        self.teacher, self.student, self.teacher_drives = teacher, student, teacher_drives
        self.name = "dagger"
        from ppuu.control.base import Requirements, requirements_of

        reqs = [requirements_of(teacher)] + ([requirements_of(student)] if student is not None else [])
        self.requirements = Requirements(horizon=max(r.horizon for r in reqs),
                                         needs_log=any(r.needs_log for r in reqs),
                                         needs_oracle=any(r.needs_oracle for r in reqs))
        self.frames: list[np.ndarray] = []
        """(4, 117, 24) uint8 frames: the first window's n_cond, then one per step."""
        self.states: list[np.ndarray] = []
        """(5,) float32 states, aligned with `frames`."""
        self.labels: list[np.ndarray] = []
        """(2,) float32: the teacher's action at each step."""
        self.executed: list[np.ndarray] = []
        """(2,) float32: the action executed at each step."""
        self.window = 0

    def reset(self, ids=()) -> None:
        self.teacher.reset(ids)
        if self.student is not None:
            self.student.reset(ids)

    def act(self, obs) -> np.ndarray:
        if len(obs) != 1:
            raise ValueError(f"DaggerRecorder drives one ego, got {len(obs)} agents")
        label = np.asarray(self.teacher.act(obs), dtype=np.float32)
        own = label if self.teacher_drives else np.asarray(self.student.act(obs), dtype=np.float32)
        # Copies: the episode reuses its observation buffers from step to step.
        rasters, states = np.array(obs.rasters[0]), np.array(obs.states[0])
        if not self.frames:
            self.window = len(rasters)
            self.frames += list(rasters)
            self.states += list(states.astype(np.float32))
        else:
            if not np.array_equal(rasters[-2], self.frames[-1]):
                raise RuntimeError("DaggerRecorder: the observation's window does not continue the last "
                                   "one (the ego's frames must be consecutive)")
            self.frames.append(rasters[-1])
            self.states.append(states[-1].astype(np.float32))
        self.labels.append(label[0])
        self.executed.append(own[0])
        return own

    def arrays(self) -> dict[str, np.ndarray]:
        """frames (n_cond - 1 + S, 4, 117, 24) uint8, states (n_cond - 1 + S, 5) float32, labels and
        executed (S, 2) float32, window () int: step s's window is frames[s : s + window]."""
        return {"frames": np.stack(self.frames), "states": np.stack(self.states),
                "labels": np.stack(self.labels), "executed": np.stack(self.executed),
                "window": np.asarray(self.window)}


def teacher_drives(config: DaggerConfig, episode: int) -> bool:
    """Whether the teacher drives episode `episode` of the round: a coin of probability beta, seeded by
    (seed, round, episode) alone, so a resumed round draws the same drivers."""
    if config.beta >= 1.0:
        return True
    if config.beta <= 0.0:
        return False
    u = zlib.crc32(f"{config.seed}:{config.round}:{episode}".encode()) / 2**32
    return u < config.beta


def _teacher(world, offroad_weight: float):
    from ppuu.control.dfm_km_mpc import make_dfm_km_mpc
    from ppuu.mpc import DfmKmMpcConfig

    base = DfmKmMpcConfig()
    return make_dfm_km_mpc(world.static_map, "constant-velocity",
                           config=replace(base, cost=replace(base.cost, offroad_weight=offroad_weight)))


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    os.replace(tmp, path)


def collect_round(config: DaggerConfig, out: str | Path, progress: bool = True, egos=None, data=None,
                  teacher_factory=None) -> list:
    """Drive the round's episodes into `out`/round-K (module docstring); -> their records
    (`cosim.runtime.results.EpisodeResult`, in episode order, including those of a previous, killed run).

    egos, data: the egos (`cosim.learn.egos.TestEgo`) and their trajectories directory instead of the
    train split's (tests: a short bundled slot); teacher_factory(world): another teacher (tests)."""
    from cosim.api import run_episode
    from cosim.learn.egos import split_egos
    from cosim.runtime.results import EpisodeResult
    from cosim.runtime.world import get_world
    from ppuu.control.policy import PolicyController, policy_path

    root = Path(out) / f"round-{config.round}"
    root.mkdir(parents=True, exist_ok=True)
    settings = {"format": FORMAT, "version": VERSION, **asdict(config)}
    student_path = None
    if config.student:
        student_path = policy_path(config.method, config.student)
        from ppuu import checkpoints

        settings["student_weights_sha256"] = checkpoints.read_meta(student_path)["weights_sha256"]
    meta = root / "round.json"
    if meta.exists():
        if json.loads(meta.read_text()) != settings:
            raise InputError(f"{meta}: this round was collected with other settings; use another --round "
                             f"or --out")
    else:
        tmp = meta.with_name(f".round.json.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(settings, indent=1) + "\n")
        os.replace(tmp, meta)
    if egos is None:
        data, egos = split_egos("train", -(-config.episodes // 3))  # the list's three slots
    egos = list(egos)[:config.episodes]
    make_teacher = teacher_factory or (lambda w: _teacher(w, config.offroad_weight))
    world = get_world(data)
    records_path = root / "records.jsonl"
    done = {}
    if records_path.exists():
        for line in records_path.read_text().splitlines():
            r = json.loads(line)
            done[r["dagger_episode"]] = r
    from tqdm import tqdm

    results = []
    for k, ego in enumerate(tqdm(egos, desc=f"dagger round {config.round}", disable=not progress)):
        path = root / f"episode-{k:03d}.npz"
        if path.exists() and k in done:
            results.append(EpisodeResult.from_dict({x: v for x, v in done[k].items()
                                                    if x not in ("dagger_episode", "teacher_drives")}))
            continue
        drives = teacher_drives(config, k)
        student = (PolicyController(config.method, student_path) if student_path is not None and not drives
                   else None)
        rec = DaggerRecorder(make_teacher(world), student, drives)
        r = run_episode(rec, slot=ego.slot, traffic=config.traffic, vehicle_id=ego.vehicle_id,
                              seed=config.seed, max_steps=config.max_steps, data=data,
                              start_frame=ego.start_frame)
        if r.outcome == "error":
            raise RuntimeError(f"dagger episode {k} ({ego.slot} vehicle {ego.vehicle_id}): {r.error}")
        arrays = rec.arrays()
        arrays.update(length=np.float32(world.log(ego.slot).track(ego.vehicle_id).length),
                      width=np.float32(world.log(ego.slot).track(ego.vehicle_id).width))
        _save_npz(path, arrays)
        with open(records_path, "a") as fh:
            fh.write(json.dumps({**json.loads(r.to_json()), "dagger_episode": k, "teacher_drives": drives})
                     + "\n")
        results.append(r)
    return results
