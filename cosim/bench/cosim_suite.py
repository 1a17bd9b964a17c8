"""Measurements behind scripts/bench.py, all taken side by side in one process (ratios, not absolutes,
are what these noisy machines can compare).

* `sumo_raw`: simulationStep alone, every logged vehicle driven by SUMO (congested slot);
* `replay_floor`: the least a replay step can cost: simulationStep plus one moveToXY (and
  setPreviousSpeed) per replayed vehicle, from precomputed per-frame arrays, nothing else;
* `cosim_replay` / `cosim_sumo`: the full co-simulation step of an episode (providers, ego, step, our
  collision and off-road tests, the ego raster, its PPUU costs, the observation) with the IDM as the
  (near-free) controller, over the same frames;
* `cosim_agents`: the full co-simulation step with every logged vehicle IDM-driven (`--traffic idm`,
  ~150 controlled agents on the congested part of a slot): each agent observes its own raster (one
  batched render), all act through one `act`, one kinematic step, one placement pass, one judge; steps/s,
  ms per vehicle and where the time goes (`cosim.runtime.episode.StepTimings`);
* `render`: rasters/s in batches of 150 and ms for one (ppuu.bench.raster.bench_rasteriser);
* `dfm_km_mpc`: the planner per step, split into environment prediction and optimisation, for one ego
  and for 150 at once, on observations recorded from a real episode.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from cosim.runtime.episode import Episode, EpisodeConfig
from cosim.runtime.keys import episode_key
from cosim.runtime.specs import ControllerSpec, parse_traffic
from cosim.sim.sumo import SumoSession
from cosim.sim.traffic.base import VCLASS_TYPES, install_routes_and_types, route_for
from cosim.sim.traffic.sumo_driven import SumoProvider
from ppuu.control.baselines import IdmController
from ppuu.observation import Neighbours, Observation


def _busy_vehicle(world, slot: str) -> int:
    """An episode vehicle from the middle of the slot (dense traffic around it)."""
    ids = world.episode_vehicles(slot)
    return int(ids[len(ids) // 2])


def bench_sumo_raw(world, slot: str, frames: int) -> dict:
    log = world.log(slot)
    f0 = log.first_frame + 300
    times, counts = [], []
    with SumoSession(world.net_file) as session:
        provider = SumoProvider(session, log, list(log.tracks))
        for f in range(log.first_frame, f0 + frames):
            provider.place(f)
            t0 = time.perf_counter()
            session.step()
            if f >= f0:
                times.append(time.perf_counter() - t0)
                counts.append(session.sim.vehicle.getIDCount())
    return {"steps_per_s": len(times) / sum(times), "ms_per_step": 1e3 * statistics.mean(times),
            "mean_vehicles": float(np.mean(counts))}


def bench_replay_floor(world, slot: str, f0: int, frames: int, exclude: int) -> dict:
    """simulationStep + one moveToXY per replayed vehicle over frames [f0, f0 + frames)."""
    log = world.log(slot)
    ids = np.array(sorted(v for v in log.tracks if v != exclude), dtype=np.int64)
    # Everything Python-side is precomputed: per frame the ids, positions, angles and speeds.
    plan = []
    for f in range(f0 - 20, f0 + frames):
        rows = log.at(f, ids)
        plan.append((f, [str(v) for v in rows.vehicle_id], rows.front.tolist(),
                     rows.angle.tolist(), rows.speed.tolist()))
    times, counts = [], []
    with SumoSession(world.net_file) as session:
        install_routes_and_types(session)
        veh = session.sim.vehicle
        # The same bound calls as the replay step (`SumoSession.calls`): the floor is the cheapest way.
        move, set_speed = session.calls.move_to_xy, session.calls.set_previous_speed
        active: set[str] = set()
        for f, sids, fronts, angles, speeds in plan:
            t0 = time.perf_counter()
            now = set(sids)
            for sid in active - now:
                veh.remove(sid)
            for sid, (x, y), a, v in zip(sids, fronts, angles, speeds, strict=True):
                if sid not in active:
                    track = log.track(int(sid))
                    veh.add(sid, route_for(x, int(track.lane[0])), typeID=VCLASS_TYPES[int(track.v_class)],
                            depart="now")
                    veh.setSpeedMode(sid, 0)
                    veh.setLaneChangeMode(sid, 0)
                move(sid, "", -1, x, y, a, 2)
                set_speed(sid, v)
            active = now
            session.step()
            if f >= f0:
                times.append(time.perf_counter() - t0)
                counts.append(len(sids))
    return {"steps_per_s": len(times) / sum(times), "ms_per_step": 1e3 * statistics.mean(times),
            "mean_vehicles": float(np.mean(counts))}


def bench_cosim(world, slot: str, vid: int, traffic: str, frames: int) -> dict:
    start = int(world.log(slot).track(vid).frames[0])
    # The IDM drives the whole way in a jam (a constant-speed car would crash within seconds) and costs
    # ~0.03 ms, so the figure is the co-simulation's own.
    key = episode_key(world, slot, vid, start, ControllerSpec("idm"), parse_traffic(traffic))
    r = Episode(world, key, IdmController(), EpisodeConfig(max_steps=frames)).run()
    return {"ms_per_step": r.ms_per_step, "steps_per_s": 1e3 / r.ms_per_step, "steps": r.steps,
            "outcome": r.outcome, "ms_controller": r.ms_controller}


class _Counting:
    """A traffic controller (the IDM by default), counting the agents of each `act` call."""

    def __init__(self, inner=None):
        self.inner = inner if inner is not None else IdmController()
        self.sizes: list[int] = []
        self.ms: list[float] = []
        """Wall time of each `act` [ms]."""

    def __getattr__(self, name):  # requirements, name, ... of the wrapped controller
        return getattr(self.inner, name)

    def reset(self, *args, **kwargs):
        return self.inner.reset(*args, **kwargs)

    def act(self, obs):
        self.sizes.append(len(obs))
        t0 = time.perf_counter()
        out = self.inner.act(obs)
        self.ms.append((time.perf_counter() - t0) * 1e3)
        return out


def bench_agents(world, slot: str, vid: int, frames: int, traffic: str = "idm", controller=None) -> dict:
    """One co-simulation step with every other vehicle driven by the traffic controller `traffic` (the
    IDM, a learned policy 'cfm-km-pl', the planner 'dfm-km-mpc', ...), each observing its own raster, all
    in one `act` per step.  `controller`: that controller, built by the caller (non-default options);
    default: built from `traffic`."""
    from cosim.runtime.controller_factory import build_traffic_controller
    log = world.log(slot)
    for v in log.tracks:  # the per-vehicle log states are built once per process: not part of a step
        log.agent_log(v)
    start = int(log.track(vid).frames[0])
    spec = parse_traffic(traffic)  # canonical (a learned policy: its checkpoint and weights hash)
    name = spec.text
    key = episode_key(world, slot, vid, start, ControllerSpec("idm"), spec)
    if controller is None and traffic != "idm":
        controller = build_traffic_controller(name, world)
    counting = _Counting(controller)
    ep = Episode(world, key, IdmController(), EpisodeConfig(max_steps=frames),
                 traffic_controllers={name: counting})
    r = ep.run()
    tm = ep.timings
    steps = max(tm.steps, 1)
    agents = float(np.mean(counting.sizes[-steps:])) + 1.0 if counting.sizes else 1.0
    parts = {k: v / steps for k, v in asdict(tm).items() if k != "steps"}
    parts["ego_controller"] = r.ms_controller
    total = r.ms_per_step
    if traffic != "idm" and counting.ms:
        # The episode's own per-step time holds the acts of all its controlled steps but one, and the
        # first act (a cold policy cache encodes every window in full) falls before them: the step is
        # its other parts plus the mean of the warm acts (the first one is reported apart).
        warm = counting.ms[1:] or counting.ms
        parts["traffic_act"] = float(np.mean(warm))
        total = sum(parts.values())
    out = {"traffic": name, "ms_per_step": total, "steps_per_s": 1e3 / total, "steps": r.steps,
           "outcome": r.outcome, "mean_agents": agents, "ms_per_vehicle": total / agents, "ms_parts": parts,
           "vehicles": r.vehicles, "traffic_collisions": r.traffic_collisions,
           "traffic_off_road": r.traffic_off_road, "act_calls": len(counting.sizes),
           "act_ms_first": counting.ms[0] if counting.ms else 0.0}
    inner = counting.inner
    if hasattr(inner, "encoded_frames"):  # a policy: frames its feature cache had to encode
        out["encoded_frames_per_act"] = inner.encoded_frames / max(len(counting.sizes), 1)
    t = getattr(inner, "timings", None)
    if t is not None and getattr(t, "calls", 0):  # a planner: prediction vs optimisation per act
        out["planner_ms"] = {"predict": t.predict_ms / t.calls, "optimise": t.optimise_ms / t.calls}
    return out


PAPER_POLICY_SEED = 0
"""torch seed of the paper-preset policy's random initialisation (`paper_policy_checkpoint`)."""


def paper_policy(seed: int = PAPER_POLICY_SEED):
    """A CFM-KM PL `PolicyNet` of the `paper` preset with a fixed-seed random initialisation and the
    shipped policy's normaliser, in eval mode (timing only: no policy of that size is trained here)."""
    from ppuu.models.policy import PolicyNet, load_policy, policy_config, shipped_policy

    shipped = load_policy(shipped_policy("cfm-km-pl", 1))
    torch.manual_seed(seed)
    return PolicyNet(policy_config("paper"), shipped.normaliser).eval()


def paper_policy_checkpoint(directory, seed: int = PAPER_POLICY_SEED) -> str:
    """A CFM-KM PL policy of the `paper` preset (reference sizes: 80 stacked channels, nf 256, hidden 256,
    6.5 M parameters) with a fixed-seed random initialisation and the shipped policy's normaliser, saved
    in `directory`: for timing only (no policy of that size is trained here; the cost of a forward pass
    does not depend on the weights' values).  -> its path."""
    from ppuu.models.policy import save_policy

    path = save_policy(Path(directory) / f"cfm-km-pl-paper-random-s{seed}", paper_policy(seed),
                       provenance={"method": "cfm-km-pl", "preset": "paper",
                                   "weights": f"random initialisation, torch seed {seed} (timing only)"})
    return str(path.with_suffix(""))


def bench_policy_profiles(quick: bool = False) -> dict:
    """Where a batched policy pass of 150 vehicles spends its time (`ppuu.bench.policy.profile_policy`): the
    shipped cpu-preset policy (warm feature cache: one new frame per vehicle) and the paper preset (every
    window's 20 frames), fp32 with 1 and 2 intra-op threads; and the paper preset under bf16 autocast
    beside fp32 at a small batch (bf16 is emulated on a CPU without AVX512-BF16 / AMX: measured, not
    assumed), with the largest action difference bf16 makes."""
    from ppuu.bench.policy import profile_policy
    from ppuu.models.policy import load_policy, shipped_policy

    cpu = load_policy(shipped_policy("cfm-km-pl", 1))
    paper = paper_policy()
    b, reps = (16, 1) if quick else (150, 3)
    out = {"cpu_1thread": profile_policy(cpu, b, 1, reps), "paper_1thread": profile_policy(paper, b, 1, reps)}
    out["cpu_2threads"] = profile_policy(cpu, b, 2, reps)
    out["paper_2threads"] = profile_policy(paper, b, 2, reps)
    small = 4 if quick else 16
    out["paper_fp32_small"] = profile_policy(paper, small, 1, 1)
    out["paper_bf16_small"] = profile_policy(paper, small, 1, 1, autocast_bf16=True)
    g = torch.Generator().manual_seed(1)
    frames = (torch.rand(small, 20, 4, 117, 24, generator=g) < 0.15).float()
    states = torch.randn(small, 20, 5, generator=g) * 3 + torch.tensor([300.0, 20.0, 1.0, 0.0, 10.0])
    with torch.inference_mode():
        a32 = paper.clamp_and_denormalise(paper(frames, states))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            a16 = paper.clamp_and_denormalise(paper(frames, states).float())
    out["paper_bf16_max_action_diff"] = [float(v) for v in (a16 - a32).abs().amax(0)]
    out["paper_max_action_abs"] = [float(v) for v in a32.abs().amax(0)]
    out["paper_channels_last_1thread"] = profile_policy(paper, b, 1, reps, channels_last=True)  # converts it
    with torch.inference_mode():  # the input as PolicyController(channels_last=True) lays it out
        x = frames.flatten(1, 2).contiguous(memory_format=torch.channels_last).unflatten(1, (20, 4))
        acl = paper.clamp_and_denormalise(paper(x, states))
    out["paper_channels_last_max_action_diff"] = [float(v) for v in (acl - a32).abs().amax(0)]
    return out


def bench_policy_interleaved(paper_checkpoint: str, batch: int = 150, rounds: int = 3) -> dict:
    """The policy passes worth comparing, interleaved round by round so that each round's variants share
    the machine's load of the moment (other jobs' load drifts over seconds): one `PolicyController.act`
    of `batch` agents on synthetic uint8 windows for the paper preset (default layout with 1 and 2
    threads, channels-last with 1) and the shipped cpu preset (warm feature cache: consecutive windows),
    beside MKL's sgemm 2048^3 on 1 thread (what a core delivers now, GFLOP/s).  -> per variant the ms of
    each round and their median; GFLOP/s of the paper pass and of sgemm."""
    from ppuu.control.policy import PolicyController, observations_from_batch
    from ppuu.train.synthetic import synthetic_batch

    data = synthetic_batch(batch, 20, rounds + 1, torch.Generator().manual_seed(0))
    obs = observations_from_batch(data, rounds + 2)
    del data
    paper = PolicyController("cfm-km-pl", paper_checkpoint)
    flop = 2.0 * paper.policy.macs_per_sample()["total"] * batch
    fast = PolicyController("cfm-km-pl", paper_checkpoint, channels_last=True)
    variants = {
        "paper_1thread": (paper, 1),
        "paper_channels_last_1thread": (fast, 1),
        "paper_2threads": (paper, 2),
        "cpu_1thread": (PolicyController("cfm-km-pl"), 1),
    }
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    ms: dict[str, list[float]] = {k: [] for k in (*variants, "sgemm_2048_1thread")}
    old = torch.get_num_threads()
    try:
        for ctl, threads in variants.values():  # warm-up: kernels' primitives, the cpu preset's cache
            torch.set_num_threads(threads)
            ctl.act(obs[0])
        for r in range(rounds):
            for name, (ctl, threads) in variants.items():
                torch.set_num_threads(threads)
                t0 = time.perf_counter()
                ctl.act(obs[r + 1])
                ms[name].append((time.perf_counter() - t0) * 1e3)
            torch.set_num_threads(1)
            t0 = time.perf_counter()
            for _ in range(3):
                a @ b
            ms["sgemm_2048_1thread"].append((time.perf_counter() - t0) * 1e3 / 3)
    finally:
        torch.set_num_threads(old)
    med = {k: statistics.median(v) for k, v in ms.items()}
    return {"batch": batch, "rounds": rounds, "ms": ms, "ms_median": med,
            "paper_gflop_per_pass": flop / 1e9,
            "gflop_per_s": {"sgemm_2048_1thread": 2 * 2048**3 / (med["sgemm_2048_1thread"] * 1e-3) / 1e9,
                            **{k: flop / (med[k] * 1e-3) / 1e9 for k in ms if k.startswith("paper")}}}


def bench_learned_traffic(world, slot: str, quick: bool = False) -> dict:
    """~150 vehicles driven by the CFM-KM PL policy (cpu preset, one batched act; and the paper preset
    with a fixed-seed random initialisation, `paper_policy_checkpoint`) and by DFM-KM MPC
    (constant-velocity predictor, one batched plan; and `dfm-km-mpc-fast`, each car re-planning every
    5th step), each beside the IDM-driven step (`bench_agents`);
    the policies' profiles (`bench_policy_profiles`) and interleaved passes (`bench_policy_interleaved`)."""
    import os
    import tempfile

    torch.set_num_threads(1)
    vid = _busy_vehicle(world, slot)
    out = {
        "slot": slot,
        "torch_threads": torch.get_num_threads(),
        "load_average_start": list(os.getloadavg()),  # 1, 5, 15 min: how busy the shared cores were
        "idm": bench_agents(world, slot, vid, 5 if quick else 100, "idm"),
        "cfm_km_pl": bench_agents(world, slot, vid, 5 if quick else 100, "cfm-km-pl"),
    }
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = paper_policy_checkpoint(tmp)
        paper = bench_agents(world, slot, vid, 2 if quick else 20, f"cfm-km-pl@{ckpt}")
        paper["preset"] = "paper"
        paper["weights"] = f"random initialisation, torch seed {PAPER_POLICY_SEED} (timing only, untrained)"
        paper["traffic"] = paper["traffic"].replace(str(Path(tmp)), "TMP")
        out["cfm_km_pl_paper"] = paper
        from ppuu.control.policy import PolicyController

        fast = PolicyController("cfm-km-pl", ckpt, channels_last=True)
        cl = bench_agents(world, slot, vid, 2 if quick else 20, f"cfm-km-pl@{ckpt}", controller=fast)
        cl["traffic"] = cl["traffic"].replace(str(Path(tmp)), "TMP")
        cl["channels_last"] = True
        out["cfm_km_pl_paper_channels_last"] = cl
        if not quick:  # the same with two intra-op threads (the machine's two cores, shared with SUMO)
            torch.set_num_threads(2)
            try:
                two = bench_agents(world, slot, vid, 20, f"cfm-km-pl@{ckpt}")
            finally:
                torch.set_num_threads(1)
            two["traffic"] = two["traffic"].replace(str(Path(tmp)), "TMP")
            two["torch_threads"] = 2
            out["cfm_km_pl_paper_2threads"] = two
        out["policy_interleaved"] = bench_policy_interleaved(ckpt, 16 if quick else 150, 1 if quick else 3)
    out["dfm_km_mpc"] = bench_agents(world, slot, vid, 2 if quick else 5, "dfm-km-mpc")
    # Each car re-plans every 5th step (staggered): 11 frames are two whole cycles after the first act,
    # in which every car plans.
    out["dfm_km_mpc_fast"] = bench_agents(world, slot, vid, 3 if quick else 11, "dfm-km-mpc-fast")
    out["policy_profiles"] = bench_policy_profiles(quick)
    out["load_average_end"] = list(os.getloadavg())
    return out


class _Recorder:
    """An IDM driver that keeps the observations it saw."""

    name = "recorder"

    def __init__(self):
        from ppuu.control.baselines import IdmController

        self.inner = IdmController()
        self.seen: list[Observation] = []

    def reset(self, n):
        pass

    def act(self, obs):
        # The loop's observation is a view of its ring buffers, valid for this step only.
        self.seen.append(replace(obs, rasters=obs.rasters.copy(), states=obs.states.copy()))
        return self.inner.act(obs)


def stack_observations(obs: list[Observation]) -> Observation:
    """One batched Observation of n single-agent ones (neighbours padded)."""
    m = max(o.neighbours.centre.shape[1] for o in obs)

    def pad(a, fill=0.0):
        out = np.full((1, m) + a.shape[2:], fill, dtype=a.dtype)
        out[:, : a.shape[1]] = a
        return out

    nb = Neighbours(*(np.concatenate([pad(getattr(o.neighbours, f)) for o in obs])
                      for f in ("centre", "heading", "speed", "length", "width", "valid")))
    cat = lambda f: np.concatenate([getattr(o, f) for o in obs])  # noqa: E731
    return Observation(cat("rasters"), cat("states"), cat("length"), cat("width"), cat("lane_offset"),
                       cat("lane_heading"), nb)


def bench_planner(world, slot: str, vid: int, batch_sizes=(1, 150), repeats: int = 5) -> dict:
    from ppuu.control.dfm_km_mpc import make_dfm_km_mpc

    start = int(world.log(slot).track(vid).frames[0])
    rec = _Recorder()
    Episode(world, episode_key(world, slot, vid, start, ControllerSpec("recorder")), rec,
            EpisodeConfig(max_steps=max(batch_sizes))).run()
    out = {}
    for b in batch_sizes:
        obs = stack_observations((rec.seen * (b // len(rec.seen) + 1))[:b])
        planner = make_dfm_km_mpc(world.static_map)
        planner.act(obs)  # warm-up
        planner.timings.__init__()
        for _ in range(repeats):
            planner.reset(tuple(range(b)))
            planner.act(obs)
        t = planner.timings
        out[f"batch_{b}"] = {"predict_ms": t.predict_ms / t.calls, "optimise_ms": t.optimise_ms / t.calls,
                             "total_ms": (t.predict_ms + t.optimise_ms) / t.calls,
                             "ms_per_ego": (t.predict_ms + t.optimise_ms) / t.calls / b}
    return out


def run_all(world, slot: str, quick: bool = False) -> dict:
    torch.set_num_threads(1)
    frames = 60 if quick else 400
    vid = _busy_vehicle(world, slot)
    f0 = int(world.log(slot).track(vid).frames[0]) + 20
    from ppuu.bench.raster import bench_rasteriser

    # Floor and full step alternate over a few rounds, and the ratio is the median of the per-round
    # ratios: load from other processes drifts over seconds, and this keeps both sides under the same.
    rounds = 1 if quick else 3
    floors, fulls = [], []
    for _ in range(rounds):
        floors.append(bench_replay_floor(world, slot, f0, frames, exclude=vid))
        fulls.append(bench_cosim(world, slot, vid, "replay", frames))
    ratios = [c["ms_per_step"] / f["ms_per_step"] for f, c in zip(floors, fulls, strict=True)]
    pick = int(np.argsort(ratios)[len(ratios) // 2])
    results = {
        "slot": slot,
        "frames": frames,
        "torch_threads": torch.get_num_threads(),
        "sumo_raw": bench_sumo_raw(world, slot, frames),
        "replay_floor": floors[pick],
        "cosim_replay": fulls[pick],
        "ratio_rounds": ratios,
        "cosim_sumo": bench_cosim(world, slot, vid, "sumo", frames),
        "cosim_agents": bench_agents(world, slot, vid, frames if not quick else 30),
        "render": bench_rasteriser(batch=150, repeats=3 if quick else 20),
        "dfm_km_mpc": bench_planner(world, slot, vid, (1, 150) if not quick else (1, 8),
                                    repeats=2 if quick else 5),
    }
    results["ratio_cosim_replay_to_floor"] = ratios[pick]
    return results
