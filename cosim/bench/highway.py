"""The co-simulation beside highway-env (`bench.py --suite highway`): agent-steps per second of wall time,
both measured in one process, interleaved round by round (issue 19).

An agent-step is one simulated vehicle advanced by one step, so agent-steps/s = vehicles x steps/s.  The
two sides, chosen so that each advances every vehicle of its road with its own driver models and
observes one ego:

* highway-env `highway-v0` (`bench_highway_env`): 10 Hz simulation and 10 Hz policy (one simulation
  frame per `step`), the `Kinematics` observation (the ego and its 4 nearest vehicles, 5 features each),
  everything else the env's defaults (4 lanes, 50 other vehicles driven by highway-env's IDM and MOBIL in
  Python), no rendering, the ego on the constant `IDLE` meta-action, a fixed seed; an episode that ends
  (crash, or the 40 s limit) is reset with the next seed, outside the timed region.
* the co-simulation (`bench_cosim_sumo_vehicles`): the full step of an episode with SUMO-driven traffic
  (`cosim.bench.cosim_suite.bench_cosim(..., "sumo", ...)`, the `cosim_sumo` figure of `bench.py`): every
  logged vehicle but the ego is simulated by SUMO's car-following and lane-change models each step, the ego
  (IDM-driven) gets its raster, crash and off-road tests and its observation.  Its vehicles are those in
  the SUMO network at each controlled step, the ego included (as highway-env's `road.vehicles` includes
  it).  The `cosim_agents` figure (every vehicle rendered and driven through our `act`) does far more
  per vehicle than highway-env's traffic does and is not the counterpart.

highway-env is an optional extra (`pip install -e ".[highway]"`): without it the suite is skipped with
`skip_line()`.
"""

from __future__ import annotations

import importlib
import os
import time
from dataclasses import asdict, dataclass

import numpy as np

INSTALL_COMMAND = 'pip install -e ".[highway]"'
"""What brings highway-env in (the `highway` extra of pyproject.toml: highway-env 1.12)."""


@dataclass(frozen=True)
class HighwayEnvConfig:
    """The highway-env side of the comparison (the issue's setting: `highway-v0`, 10/10 Hz, Kinematics)."""

    env_id: str = "highway-v0"
    simulation_frequency: int = 10
    """Simulation frames per second of simulated time [Hz]: the co-simulation's 0.1 s step."""
    policy_frequency: int = 10
    """Actions per second [Hz]; equal to the simulation frequency, so one `step` is one frame."""
    observation: str = "Kinematics"
    steps: int = 200
    """Timed `step` calls per run (200 = 20 s of the 40 s episode at 10 Hz: no reset unless the ego
    crashes; short, so that the rounds of `bench_highway_comparison` interleave finely)."""
    seed: int = 0
    """Seed of the first `reset`; each later reset uses the next one."""
    action: str = "IDLE"
    """The constant `DiscreteMetaAction` of the ego (keep lane and speed)."""


def skip_line() -> str | None:
    """None when highway-env can be imported, else the one line the suite prints instead of running."""
    try:
        _import_highway_env()
    except ImportError as exc:
        return (f"highway suite skipped: highway-env is not installed ({exc}); install it with "
                f"{INSTALL_COMMAND}")
    return None


def _import_highway_env():
    # pygame (which highway-env imports) prints a banner on stdout at import: bench.py prints JSON there.
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    return importlib.import_module("highway_env")


def bench_highway_env(config: HighwayEnvConfig = HighwayEnvConfig()) -> dict:
    """`config.steps` timed `env.step` calls of highway-env (module docstring).

    Returns {"version", "steps", "resets", "steps_per_s", "ms_per_step", "cpu_ms_per_step" (this thread's
    CPU time: what other processes on a shared machine inflate far less than the wall time),
    "mean_vehicles" (vehicles on the road after each step, ego included), "agent_steps_per_s" (sum of
    those counts / timed seconds), "agent_steps_per_cpu_s", "observation_shape", "config" (this config
    as a dict)}."""
    import gymnasium as gym

    highway_env = _import_highway_env()
    env = gym.make(config.env_id, render_mode=None, config={
        "simulation_frequency": config.simulation_frequency,
        "policy_frequency": config.policy_frequency,
        "observation": {"type": config.observation},
    })
    try:
        road_env = env.unwrapped
        obs, _ = env.reset(seed=config.seed)
        action = road_env.action_type.actions_indexes[config.action]
        seconds, cpu_seconds, vehicle_steps, resets = 0.0, 0.0, 0, 0
        for _ in range(config.steps):
            t0, c0 = time.perf_counter(), time.thread_time()
            obs, _, terminated, truncated, _ = env.step(action)
            seconds += time.perf_counter() - t0
            cpu_seconds += time.thread_time() - c0
            vehicle_steps += len(road_env.road.vehicles)
            if terminated or truncated:
                resets += 1
                obs, _ = env.reset(seed=config.seed + resets)
    finally:
        env.close()
    return {"version": getattr(highway_env, "__version__", _dist_version("highway-env")),
            "steps": config.steps, "resets": resets, "steps_per_s": config.steps / seconds,
            "ms_per_step": 1e3 * seconds / config.steps, "cpu_ms_per_step": 1e3 * cpu_seconds / config.steps,
            "mean_vehicles": vehicle_steps / config.steps, "agent_steps_per_s": vehicle_steps / seconds,
            "agent_steps_per_cpu_s": vehicle_steps / cpu_seconds, "observation_shape": list(np.shape(obs)),
            "config": asdict(config)}


def _dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def bench_cosim_sumo_vehicles(world, slot: str, vid: int, frames: int) -> dict:
    """The full co-simulation step with SUMO-driven traffic (`cosim.bench.cosim_suite.bench_cosim`'s episode:
    ego `vid` IDM-driven from its first frame, `frames` controlled steps), with the number of vehicles in
    SUMO at each controlled step.

    Returns {"ms_per_step", "steps_per_s", "steps", "outcome", "mean_vehicles", "agent_steps_per_s",
    "cpu_ms_per_step", "agent_steps_per_cpu_s"}: the wall figures are the episode's own
    (`EpisodeResult.ms_per_step`); the CPU time is this thread's (libsumo runs SUMO in it) between
    consecutive controlled steps, the first excluded (it follows the untimed set-up)."""
    from cosim.runtime.episode import Episode, EpisodeConfig
    from cosim.runtime.keys import episode_key
    from cosim.runtime.specs import ControllerSpec, parse_traffic
    from ppuu.control.baselines import IdmController

    start = int(world.log(slot).track(vid).frames[0])
    key = episode_key(world, slot, vid, start, ControllerSpec("idm"), parse_traffic("sumo"))
    ep = Episode(world, key, IdmController(),
                 EpisodeConfig(max_steps=frames))
    counts: dict[int, int] = {}
    cpu: dict[int, float] = {}

    def count(steps: int, _cap) -> None:
        # Called once per controlled step, between steps, outside the episode's timed regions.  Every
        # provider shares the one session; the ego is in it too.
        if steps and steps not in counts:
            cpu[steps] = time.thread_time()
            counts[steps] = ep._providers[0].session.sim.vehicle.getIDCount()

    r = ep.run(on_step=count)
    if r.outcome == "error":
        raise RuntimeError(f"co-simulation episode failed: {r.error}")
    mean_vehicles = float(np.mean(list(counts.values()))) if counts else 0.0
    marks = [cpu[k] for k in sorted(cpu)]
    cpu_ms = 1e3 * (marks[-1] - marks[0]) / (len(marks) - 1) if len(marks) > 1 else float("nan")
    return {"ms_per_step": r.ms_per_step, "steps_per_s": 1e3 / r.ms_per_step, "steps": r.steps,
            "outcome": r.outcome, "mean_vehicles": mean_vehicles,
            "agent_steps_per_s": mean_vehicles * 1e3 / r.ms_per_step, "cpu_ms_per_step": cpu_ms,
            "agent_steps_per_cpu_s": mean_vehicles * 1e3 / cpu_ms}


def bench_highway_comparison(world, slot: str, quick: bool = False, rounds: int | None = None) -> dict:
    """highway-env and the co-simulation, interleaved over `rounds` rounds (default 5, 1 when quick) so
    that each round's pair shares the machine's load of the moment; the ratio of agent-steps/s
    (co-simulation / highway-env) per round and the median round's.  Returns {"highway_env", "cosim" (the
    figures of the median round), "ratio_rounds", "ratio_per_vehicle" (the median round's ratio of
    agent-steps/s), "ratio_steps_per_s" (the same round's ratio of steps/s, not per vehicle),
    "ratio_per_vehicle_cpu_rounds" / "ratio_per_vehicle_cpu" (the same in CPU time, and its median),
    "load_average_start" / "_end" (1, 5, 15 min), ...}."""
    from cosim.bench.cosim_suite import _busy_vehicle

    rounds = rounds if rounds is not None else (1 if quick else 5)
    cfg = HighwayEnvConfig(steps=30 if quick else 200)
    frames = 60 if quick else 400
    vid = _busy_vehicle(world, slot)
    load_start = list(os.getloadavg())
    hw, co = [], []
    for k in range(rounds):
        # A-B, then B-A: a load that drifts within a round weighs on both sides alike over two rounds.
        if k % 2:
            co.append(bench_cosim_sumo_vehicles(world, slot, vid, frames))
        hw.append(bench_highway_env(cfg))
        if not k % 2:
            co.append(bench_cosim_sumo_vehicles(world, slot, vid, frames))
    ratios = [c["agent_steps_per_s"] / h["agent_steps_per_s"] for h, c in zip(hw, co, strict=True)]
    pick = int(np.argsort(ratios)[len(ratios) // 2])
    cpu_ratios = [c["agent_steps_per_cpu_s"] / h["agent_steps_per_cpu_s"]
                  for h, c in zip(hw, co, strict=True)]
    return {"slot": slot, "vehicle": vid, "rounds": rounds, "highway_env": hw[pick], "cosim": co[pick],
            "ratio_rounds": ratios, "ratio_per_vehicle": ratios[pick],
            "ratio_steps_per_s": co[pick]["steps_per_s"] / hw[pick]["steps_per_s"],
            "ratio_per_vehicle_cpu_rounds": cpu_ratios, "ratio_per_vehicle_cpu": float(np.median(cpu_ratios)),
            "load_average_start": load_start, "load_average_end": list(os.getloadavg())}
