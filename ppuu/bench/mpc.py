"""Benchmarks of the MPC planners: a synthetic I-80-like scene with its frames (`_bench_scene`, also used
by the tests), the time of one DFM-KM planning step in it (`bench_mpc`), and one DFM-KM MPC controller
step against one CFM-KM MPC step with learned forward models, the paper's schedule, beside the same DFM-KM
steps with the forward model unrolled as before its inference loop (`bench_mpc_vs_cfm`, an A/B in one run).

  python -m ppuu.bench.mpc [--steps 4] [--rounds 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from ppuu import kinematics
from ppuu.mpc import DfmKmMpc, DfmKmMpcConfig
from ppuu.raster_spec import CH_LANES, CH_OFFROAD, CH_VEHICLES


def _bench_scene(batch: int, horizon: int = 30, seed: int = 0, dtype=torch.float32, first_lane: int = 2):
    """A synthetic I-80-like scene: 6 lanes of 3.7 m, off-road on both sides, traffic at constant
    velocity, rendered around each ego's constant-velocity reference with anti-aliased edges.
    Returns (ego_states (B,5), ref_states (B,T,5), frames (B,T,3,117,24), lengths, widths)."""
    from ppuu.raster_spec import DEFAULT_SPEC as spec

    gen = torch.Generator().manual_seed(seed)
    lanes, lw, dt = 6, 3.7, kinematics.DT
    b = torch.arange(batch)
    lane = (b + first_lane) % lanes
    v = 8.0 + (b * 7 % 20).to(dtype)
    ego = torch.stack(
        [torch.full((batch,), 100.0), -(lane.to(dtype) + 0.5) * lw, torch.ones(batch), torch.zeros(batch), v],
        dim=1,
    ).to(dtype)
    lengths = torch.full((batch,), 4.6, dtype=dtype)
    widths = torch.full((batch,), 1.9, dtype=dtype)
    ref = kinematics.rollout(ego, torch.zeros(batch, horizon, 2, dtype=dtype))
    # Other cars: per ego, 3 per lane within +-40 m, constant speed.
    n = lanes * 3
    car_lane = torch.arange(n) % lanes
    car_x = 100.0 + (torch.rand(batch, n, generator=gen) * 80 - 40)
    car_y = -(car_lane.to(dtype) + 0.5) * lw + torch.randn(batch, n, generator=gen) * 0.3
    car_v = v[:, None] + torch.randn(batch, n, generator=gen) * 2.0
    t = (torch.arange(horizon) + 1).to(dtype) * dt
    fwd, left = spec.pixel_offsets(dtype=dtype)
    centre = ref[..., :2] + lengths[:, None, None] / 2 * ref[..., 2:4]  # (B, T, 2)
    wx = centre[..., 0, None, None] + fwd[:, None]  # (B, T, rows, 1): heading is +x
    wy = centre[..., 1, None, None] + left[None, :]  # (B, T, 1, cols)
    px = spec.pixel

    def cover(d, half):  # anti-aliased coverage of |d| <= half
        return ((half - d.abs()) / px + 0.5).clamp(0.0, 1.0)

    frames = torch.zeros(batch, horizon, 3, spec.rows, spec.cols, dtype=dtype)
    for k in range(lanes + 1):
        frames[:, :, CH_LANES] = torch.maximum(
            frames[:, :, CH_LANES], (1 - (wy + k * lw).abs() / px).clamp_min(0.0).expand_as(frames[:, :, 0])
        )
    off = cover(wy + lanes * lw / 2, lanes * lw / 2)
    frames[:, :, CH_OFFROAD] = (1 - off).expand_as(frames[:, :, 0])
    cx = car_x[:, None, :] + car_v[:, None, :] * t[None, :, None]  # (B, T, n)
    for c in range(n):
        box = cover(wx - cx[:, :, c, None, None], 2.3) * cover(wy - car_y[:, None, c, None, None], 0.95)
        frames[:, :, CH_VEHICLES] = torch.maximum(frames[:, :, CH_VEHICLES], box)
    return ego, ref, frames, lengths, widths


def bench_mpc(batch: int = 1, repeats: int = 10, threads: int = 1, backend: str = "sparse") -> dict:
    """Time of one DFM-KM planning step (the whole `plan` call, frames given) for `batch` egos.

    Uses the synthetic scene of `_bench_scene` (egos cycling through the lanes from the third:
    batch 1 is a middle lane) and `threads` intra-op threads (restored after).  Returns
    {"batch", "backend", "threads", "repeats", "ms_per_step" (median wall time), "ms_min",
    "cpu_ms_per_step" (median CPU time of this thread: robust to other processes on the machine),
    "ms_per_ego" (median wall / batch), "pixels_per_frame" (non-zero entries per frame)}.
    """
    ego, ref, frames, lengths, widths = _bench_scene(batch)
    mpc = DfmKmMpc(DfmKmMpcConfig(backend=backend))
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        mpc.plan(ego, ref, frames, lengths, widths)  # warm-up (allocates the workspace)
        wall, cpu = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            mpc.plan(ego, ref, frames, lengths, widths)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    finally:
        torch.set_num_threads(old)
    img = frames[:, :, :3]
    occupied = ((img[:, :, CH_LANES] > 0) | (img[:, :, CH_OFFROAD] > 0)).sum()
    occupied = occupied + (img[:, :, CH_VEHICLES] > 0).sum()
    med = statistics.median(wall) * 1e3
    return {
        "batch": batch,
        "backend": backend,
        "threads": threads,
        "repeats": repeats,
        "ms_per_step": med,
        "ms_min": min(wall) * 1e3,
        "cpu_ms_per_step": statistics.median(cpu) * 1e3,
        "ms_per_ego": med / batch,
        "pixels_per_frame": float(occupied) / (batch * frames.shape[1]),
    }


def _step_loop(fm):
    """`fm.unroll` as it ran before `ForwardModel._unroll_inference`: T calls of `ForwardModel.step` under
    no_grad (the A/B baseline of `bench_mpc_vs_cfm`; frames and plans are bit-identical to the new
    loop's, which the benchmark checks)."""
    from ppuu.models.forward import Rollout

    def unroll(context_images, context_states=None, *, km_states=None, horizon=None):
        # The predictors call unroll in inference mode; the baseline ran under plain no_grad.
        with torch.inference_mode(False), torch.no_grad():
            window = fm.window(context_images, context_states)
            images = []
            for t in range(horizon if km_states is None else km_states.shape[1]):
                out = fm.step(window, None if km_states is None else km_states[:, t])
                window = out.window
                images.append(out.image)
            return Rollout(torch.stack(images, 1), None, None)

    return unroll


def bench_mpc_vs_cfm(observations=None, steps: int = 4, rounds: int = 2, cfm_km: str = "cfm-km-cpu",
                     dfm_km: str = "dfm-km-cpu", threads: int = 1) -> dict:
    """One DFM-KM MPC controller step against one CFM-KM MPC step (issue 19: "the same learned forward
    model, the paper's schedule"), each DFM-KM variant also with its forward model unrolled the old way.

    Controllers (default configs, every step predicted and planned): "cfm_km_mpc"
    (CfmKmMpcController(cfm_km)); "dfm_km_mpc_same_fm" (DfmKmMpcController(ZeroActionPredictor(cfm_km)):
    the paper's set-up and table2.py's `dfm_over_cfm_km_mpc_same_fm`); "dfm_km_mpc_learned" (the learned
    DFM-KM predictor of dfm_km: `dfm_over_cfm_km_mpc`); and "..._step_loop", the same two with
    `_step_loop` (the baseline).

    observations: a list of consecutive single-ego Observations (default: steps + 1 windows of a
    synthetic batch, `ppuu.train.synthetic`; the cost of learned frames does not depend on their content:
    every pixel is an entry of the sparse C^km).  The first is a warm-up; then each of `rounds` rounds
    runs the `steps` others through every controller, the order rotating per step so that load drifts
    reach all alike.  `threads` torch threads (restored after).

    Returns {"controllers": {name: {"ms", "cpu_ms" (medians of wall / this thread's CPU time),
    "predict_ms", "optimise_ms" (DFM-KM: medians of the controller's own split, wall)}}, "ratios":
    {"<dfm variant>": {"wall", "cpu"}} (DFM-KM / CFM-KM), "identical" (the baseline's actions equal the
    new loop's, bit for bit), "steps", "rounds", "threads", "load_average" (before, after)}."""
    from ppuu.batch import Batch
    from ppuu.control.cfm_km_mpc import CfmKmMpcController
    from ppuu.control.dfm_km_mpc import DfmKmMpcController
    from ppuu.control.policy import observations_from_batch, resolve_fm
    from ppuu.control.predictors import LearnedDfmKmPredictor, ZeroActionPredictor
    from ppuu.models import load_forward_model
    from ppuu.train.synthetic import synthetic_batch

    if observations is None:
        b = synthetic_batch(1, 20, steps + 1, torch.Generator().manual_seed(0))
        observations = observations_from_batch(Batch(**b.__dict__), steps + 1)
    if len(observations) < steps + 1:
        raise ValueError(f"bench_mpc_vs_cfm: {steps + 1} observations needed, got {len(observations)}")
    obs = observations[: steps + 1]
    cfm_path, dfm_path = resolve_fm(cfm_km), resolve_fm(dfm_km)

    def same_fm(old: bool):
        pred = ZeroActionPredictor(load_forward_model(cfm_path))
        if old:
            pred.fm.unroll = _step_loop(pred.fm)  # an instance attribute shadows the method
        return DfmKmMpcController(pred)

    def learned(old: bool):
        pred = LearnedDfmKmPredictor(load_forward_model(dfm_path), label="dfm-km")
        if old:
            pred.model.unroll = _step_loop(pred.model)
        return DfmKmMpcController(pred)

    ctl = {"cfm_km_mpc": CfmKmMpcController(cfm_path),
           "dfm_km_mpc_same_fm": same_fm(False), "dfm_km_mpc_same_fm_step_loop": same_fm(True),
           "dfm_km_mpc_learned": learned(False), "dfm_km_mpc_learned_step_loop": learned(True)}
    names = list(ctl)
    wall = {k: [] for k in names}
    cpu = {k: [] for k in names}
    split = {k: [] for k in names}
    actions = {k: [] for k in names}
    load0 = os.getloadavg()
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for k in names:  # warm-up: allocations, oneDNN primitives
            ctl[k].act(obs[0])
        for r in range(rounds):
            for i, o in enumerate(obs[1:]):
                shift = (r * steps + i) % len(names)
                for k in names[shift:] + names[:shift]:
                    c = ctl[k]
                    before = getattr(c, "timings", None)
                    p0, q0 = (before.predict_ms, before.optimise_ms) if before else (0.0, 0.0)
                    t0, c0 = time.perf_counter(), time.thread_time()
                    a = c.act(o)
                    wall[k].append((time.perf_counter() - t0) * 1e3)
                    cpu[k].append((time.thread_time() - c0) * 1e3)
                    if before:
                        split[k].append((c.timings.predict_ms - p0, c.timings.optimise_ms - q0))
                    if r == 0:
                        actions[k].append(a)
    finally:
        torch.set_num_threads(old_threads)
    figs = {}
    for k in names:
        figs[k] = {"ms": statistics.median(wall[k]), "cpu_ms": statistics.median(cpu[k])}
        if split[k]:
            figs[k]["predict_ms"] = statistics.median(p for p, _ in split[k])
            figs[k]["optimise_ms"] = statistics.median(q for _, q in split[k])
    cfm = figs["cfm_km_mpc"]
    ratios = {k: {"wall": figs[k]["ms"] / cfm["ms"], "cpu": figs[k]["cpu_ms"] / cfm["cpu_ms"]}
              for k in names if k != "cfm_km_mpc"}
    identical = all(
        all((x == y).all() for x, y in zip(actions[k], actions[k + "_step_loop"], strict=True))
        for k in ("dfm_km_mpc_same_fm", "dfm_km_mpc_learned"))
    return {"controllers": figs, "ratios": ratios, "identical": bool(identical), "steps": steps,
            "rounds": rounds, "threads": threads, "load_average": [load0[0], os.getloadavg()[0]],
            "forward_models": {"cfm-km": cfm_path.name, "dfm-km": dfm_path.name}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=4, help="timed observations per round (default 4)")
    p.add_argument("--rounds", type=int, default=2, help="rounds over them (default 2)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = p.parse_args(argv)
    res = bench_mpc_vs_cfm(steps=args.steps, rounds=args.rounds, threads=args.threads)
    text = json.dumps(res, indent=1)
    print(text)
    for k, r in res["ratios"].items():
        f = res["controllers"][k]
        print(f"{k:30s} {f['ms']:8.1f} ms (CPU {f['cpu_ms']:7.1f}; predict {f['predict_ms']:6.1f} + optimise "
              f"{f['optimise_ms']:5.1f} wall)  / CFM-KM MPC: x{r['wall']:.3f} wall, x{r['cpu']:.3f} CPU")
    c = res["controllers"]["cfm_km_mpc"]
    print(f"cfm_km_mpc {c['ms']:.1f} ms (CPU {c['cpu_ms']:.1f}); plans identical to the baseline's: "
          f"{res['identical']}; load average {res['load_average']}")
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
