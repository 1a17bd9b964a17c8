"""Scripted scenarios; first of all the paper's stress test.

Stress test (paper, "Stress-testing"): the ego cruises in its lane between two cars, and the car in front
brakes suddenly.  It is built directly in SUMO from a synthetic log: the leader's braking is scripted and
replayed, the follower is SUMO-driven (Krauss: it sees and reacts to the ego) or, optionally, replayed at
constant speed (it then rams an ego that stops), and the ego follows its log for the 2 s context, then
the controller drives.  The neighbouring lanes are free, so braking and swerving are both open.
Pass = no collision and no off-road for `duration` seconds after the start.

Protocols (`cosim.runtime.protocols`): the stress test runs under any of them, but only their judge applies
(what counts as a collision and as off-road, and under 'v' that only an ahead collision ends the
episode); the take-over stays at 2 s and the success is surviving `duration`, since the scenario's
timing is what it tests and its synthetic road has no reference take-over or success line.  Under 'v'
the line also says `pass_alt` (survived without an ahead collision, V's success_rate_alt).
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from cosim.errors import InputError
from cosim.ngsim import VehicleTrack
from cosim.runtime.episode import Episode, EpisodeConfig
from cosim.runtime.results import append_result
from cosim.runtime.specs import ControllerSpec, TrafficSpec
from cosim.sim.traffic.log import LogIndex
from ppuu.costs import LANE_WIDTH
from ppuu.kinematics import DT
from ppuu.observation import CONTEXT

EGO_ID, LEADER_ID, FOLLOWER_ID = 1, 2, 3
CAR_LENGTH, CAR_WIDTH = 4.6, 1.8


@dataclass(frozen=True)
class StressConfig:
    """One setting of the stress test."""

    speed: float = 25.0
    """Cruise speed of all three cars [m/s] (90 km/h)."""
    gap_front: float = 15.0
    """Bumper-to-bumper gap from the ego to the leader at the start [m]."""
    gap_back: float = 15.0
    """Gap from the follower to the ego [m]."""
    decel: float = 8.0
    """The leader's braking [m/s^2] (8 is an emergency stop)."""
    brake_at: float = 3.0
    """When the leader brakes [s after the start]; the controller takes over at 2 s."""
    final_speed: float = 0.0
    """The leader brakes down to this speed [m/s] and holds it."""
    lane: int = 3
    """NGSIM lane of the three cars (1 leftmost .. 6)."""
    start_x: float = 80.0
    """x of the ego's front at the start [m]."""
    duration: float = 12.0
    """Length of the scenario [s]; surviving it is a pass."""
    follower: str = "sumo"
    """'sumo' (reacts to the ego) or 'replay' (keeps its speed whatever happens)."""

    @property
    def name(self) -> str:
        return (f"stress-v{self.speed:g}-gf{self.gap_front:g}-gb{self.gap_back:g}-d{self.decel:g}"
                f"-{self.follower}")


def _track(vid: int, front_x: np.ndarray, y: float, speed: np.ndarray, lane: int) -> VehicleTrack:
    n = len(front_x)
    front = np.column_stack([front_x, np.full(n, y)])
    heading = np.tile([1.0, 0.0], (n, 1))
    frames = np.arange(1, n + 1, dtype=np.int64)
    return VehicleTrack(
        vehicle_id=vid, segment=0, frames=frames, time=frames * DT, front=front,
        rear=front - CAR_LENGTH * heading, heading=heading, speed=speed, logged_speed=speed,
        length=CAR_LENGTH, width=CAR_WIDTH, v_class=2, lane=np.full(n, lane, dtype=np.int64),
    )


def stress_log(cfg: StressConfig) -> LogIndex:
    """The synthetic log: leader braking on schedule, ego and follower cruising."""
    n = int(round(cfg.duration / DT)) + CONTEXT + 5
    t = np.arange(n) * DT
    y = -(cfg.lane - 0.5) * LANE_WIDTH
    # Leader: constant speed, then constant deceleration down to final_speed.
    dv = np.clip((t - cfg.brake_at) * cfg.decel, 0.0, cfg.speed - cfg.final_speed)
    v_lead = cfg.speed - dv
    x_lead0 = cfg.start_x + cfg.gap_front + CAR_LENGTH
    x_lead = x_lead0 + np.concatenate([[0.0], np.cumsum(v_lead[:-1] * DT)])
    v_const = np.full(n, cfg.speed)
    x_ego = cfg.start_x + t * cfg.speed
    x_follow = cfg.start_x - cfg.gap_back - CAR_LENGTH + t * cfg.speed
    return LogIndex([
        _track(EGO_ID, x_ego, y, v_const, cfg.lane),
        _track(LEADER_ID, x_lead, y, v_lead, cfg.lane),
        _track(FOLLOWER_ID, x_follow, y, v_const, cfg.lane),
    ])


def run_stress(world, spec: ControllerSpec, cfg: StressConfig, *, seed: int = 0, record_frames: bool = False,
               protocol: str = "strict"):
    """Run one stress setting of the controller of `spec` (`cosim.runtime.specs.validate_controller`: its key
    names the weights it loads, so records of different weights differ) -> (passed, EpisodeResult,
    Episode)."""
    from cosim.runtime.controller_factory import build_controller
    from cosim.runtime.keys import episode_key

    log = stress_log(cfg)
    world.add_log(cfg.name, log)
    if spec.predictor == "oracle" and cfg.follower != "replay":
        raise InputError("the oracle predictor needs replayed traffic (use follower='replay')")
    steps = int(round(cfg.duration / DT)) - CONTEXT
    # The cap is the scenario's length: in the key, so a timeout record says what it ran to.
    key = episode_key(world, cfg.name, EGO_ID, 1, spec, TrafficSpec.label("scenario"), seed=seed,
                      protocol=protocol, max_steps=steps)
    controller = build_controller(key, world, dict(spec.factory_options()))
    ep_cfg = EpisodeConfig(max_steps=steps, success_x=float("inf"), record_frames=record_frames,
                           protocol_takeover=False)
    assignment = {LEADER_ID: "replay", FOLLOWER_ID: cfg.follower}
    episode = Episode(world, key, controller, ep_cfg, assignment=assignment)
    result = episode.run()
    passed = result.outcome in ("timeout", "success")
    return passed, result, episode


def sweep(values: dict[str, list]) -> list[StressConfig]:
    """Every combination of the given StressConfig field values."""
    names = list(values)
    return [StressConfig(**dict(zip(names, combo, strict=True)))
            for combo in itertools.product(*(values[k] for k in names))]


def _floats(text: str | None, default: float, flag: str) -> list[float]:
    if not text:
        return [default]
    out = []
    for v in text.split(","):
        try:
            x = float(v)
        except ValueError:
            raise InputError(f"{flag} {text!r}: {v!r} is not a number") from None
        if not (math.isfinite(x) and x >= 0):
            raise InputError(f"{flag} {text!r}: expected finite numbers >= 0, got {v!r}")
        out.append(x)
    return out


def main_stress(args) -> int:
    """`run_cosim.py --scenario stress`: run the sweep, print pass/fail per setting.  Inputs are checked
    first (InputError)."""
    from cosim.runtime import specs
    from cosim.runtime.world import get_world

    spec = specs.validate_controller(args.controller, args.options, args.predictor)
    protocol = specs.validate_protocols(getattr(args, "protocol", "strict"))[0]
    specs.check_out(args.out)
    if args.video:
        from cosim.eval.video import check_video_path

        specs.check_count("--video-every", getattr(args, "video_every", 1))
        check_video_path(args.video)
    specs.check_data_dir(args.data)
    world = get_world(args.data)
    base = StressConfig()
    settings = sweep({
        "speed": _floats(getattr(args, "stress_speed", None), base.speed, "--stress-speed"),
        "gap_front": _floats(getattr(args, "stress_gap", None), base.gap_front, "--stress-gap"),
        "decel": _floats(getattr(args, "stress_decel", None), base.decel, "--stress-decel"),
        "follower": [getattr(args, "stress_follower", None) or base.follower],
    })
    predictor = spec.predictor
    if predictor == "oracle" and settings[0].follower != "replay":
        raise InputError("--predictor oracle in the stress test needs --stress-follower replay")
    print(f"stress test: controller {args.controller}{' (' + predictor + ')' if predictor else ''}, "
          f"{len(settings)} setting(s), protocol {protocol}")
    n_pass = n_alt = 0
    any_error = False
    for i, cfg in enumerate(settings):
        first_video = bool(args.video) and i == 0
        passed, r, ep = run_stress(world, spec, cfg, seed=args.seed, record_frames=first_video,
                                   protocol=protocol)
        n_pass += passed
        any_error |= r.outcome == "error"
        what = "PASS" if passed else "FAIL"
        detail = f"{r.outcome}" + (f" ({r.collision} with {r.collision_with})" if r.collision else "")
        if protocol == "v":
            passed_alt = ep.arrival in ("timeout", "success") and not ep.ahead_collision
            n_alt += passed_alt
            detail += f", pass_alt {'yes' if passed_alt else 'no'}"
        print(f"  {what}  speed {cfg.speed:4.1f} m/s  gap {cfg.gap_front:4.1f} m  decel {cfg.decel:3.1f} m/s2"
              f"  follower {cfg.follower:<6}  {detail:<28} {r.ms_per_step:6.1f} ms/step"
              + (f"  error: {r.error}" if r.error else ""), flush=True)
        if args.out:
            append_result(args.out, r)
            with open(str(args.out) + ".stress.jsonl", "a") as fh:
                fh.write(json.dumps({"passed": passed, **asdict(cfg), "result": asdict(r)}) + "\n")
        if args.video and i == 0:
            from cosim.eval.video import write_episode_video

            follower = "reacts (SUMO)" if cfg.follower == "sumo" else "does not react"
            title = (f"stress test: {args.controller} at {cfg.speed:g} m/s, leader {cfg.gap_front:g} m ahead "
                     f"brakes at {cfg.decel:g} m/s\u00b2, follower {follower}")
            write_episode_video(ep.trace, world, args.video, title=title, result=r,
                                every=getattr(args, "video_every", 1))
    print(f"passed {n_pass}/{len(settings)} (protocol {protocol})"
          + (f", pass_alt {n_alt}/{len(settings)}" if protocol == "v" else ""))
    return 1 if any_error else 0



