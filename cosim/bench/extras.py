"""Two figures of issue 19 that no other `bench.py` suite measures, for `bench.py --suite all`:

* `bench_split`: recomputing the train/val/test ego split (`cosim.learn.egos.recomputed_split`, what
  `split_egos` pays on its first call when the split is not cached), apart from reading the three
  15-minute logs it needs (paid once per process by any user of those logs);
* `bench_mpc_ratio`: one DFM-KM MPC step (the learned DFM-KM predictor, the paper's schedule: predict and
  plan every step) against one CFM-KM MPC step, on the same recorded observations, interleaved step by
  step (the figure of `table2.py --bench`, `dfm_over_cfm_km_mpc`, without needing a learning dataset).
"""

from __future__ import annotations

import os
import time
from dataclasses import replace


def bench_split() -> dict:
    """Seconds to read the split's three logs (`World.log`, first time in this process) and to recompute
    the split on them (`recomputed_split`: no split cache involved).  The recordings come from
    `EgoList.data_dir` (recorded into the cache first when absent: not timed).

    Returns {"load_logs_s", "recompute_s", "episodes", "slots"}; load_logs_s is a first read only in a
    process that has not read those recordings before (`bench.py` reads them nowhere else)."""
    from cosim.learn.egos import DEFAULT_PATH, EgoList, SplitConfig, recomputed_split
    from cosim.runtime.world import get_world

    ego_list = EgoList.load(DEFAULT_PATH)
    raw = ego_list.recomputed
    config = SplitConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}) if raw \
        else SplitConfig()
    world = get_world(ego_list.data_dir(config.slots))
    t0 = time.perf_counter()
    for slot in config.slots:
        world.log(slot)
    t1 = time.perf_counter()
    table, _ = recomputed_split(world, config)
    t2 = time.perf_counter()
    return {"load_logs_s": t1 - t0, "recompute_s": t2 - t1, "episodes": int(len(table)),
            "slots": list(config.slots)}


class _Recorder:
    """An IDM ego that keeps copies of the observations it is handed (the loop's are views of its ring
    buffers, valid for one step)."""

    name = "recorder"

    def __init__(self) -> None:
        from ppuu.control.baselines import IdmController

        self.inner = IdmController()
        self.seen: list = []

    def reset(self, ids=()) -> None:
        self.inner.reset(ids)

    def act(self, obs):
        self.seen.append(replace(obs, rasters=obs.rasters.copy(), states=obs.states.copy()))
        return self.inner.act(obs)


def bench_mpc_ratio(world, slot: str, steps: int = 4, cfm_km: str = "cfm-km-cpu",
                    dfm_km: str = "dfm-km-cpu", rounds: int = 1) -> dict:
    """Issue 19's "DFM-KM MPC step / CFM-KM MPC step with the same learned forward model, the paper's
    schedule", on the observations of one recorded episode (the slot's busy vehicle, IDM-driven, replay
    traffic): `ppuu.bench.mpc.bench_mpc_vs_cfm` on them (controllers interleaved per step, one torch
    thread).  "ratio" / "ratio_cpu": DFM-KM MPC with the CFM-KM model under zero actions (the paper's
    pairing) over CFM-KM MPC, wall / CPU time; "ratio_learned": with the learned DFM-KM instead; the
    rest of bench_mpc_vs_cfm's figures under "detail"."""
    from cosim.bench.cosim_suite import _busy_vehicle
    from cosim.runtime.episode import Episode, EpisodeConfig
    from cosim.runtime.keys import episode_key
    from cosim.runtime.specs import ControllerSpec
    from ppuu.bench.mpc import bench_mpc_vs_cfm

    vid = _busy_vehicle(world, slot)
    start = int(world.log(slot).track(vid).frames[0])
    rec = _Recorder()
    Episode(world, episode_key(world, slot, vid, start, ControllerSpec("recorder")), rec,
            EpisodeConfig(max_steps=steps + 1)).run()
    if len(rec.seen) < steps + 1:
        raise RuntimeError(f"the recorded episode gave {len(rec.seen)} observations, {steps + 1} needed")
    detail = bench_mpc_vs_cfm(rec.seen[: steps + 1], steps=steps, rounds=rounds, cfm_km=cfm_km, dfm_km=dfm_km)
    same, learned = detail["ratios"]["dfm_km_mpc_same_fm"], detail["ratios"]["dfm_km_mpc_learned"]
    return {"ratio": same["wall"], "ratio_cpu": same["cpu"], "ratio_learned": learned["wall"],
            "ratio_learned_cpu": learned["cpu"], "steps": steps, "slot": slot, "vehicle": vid,
            "forward_models": {"cfm-km": cfm_km, "dfm-km": dfm_km}, "detail": detail,
            "load_average_end": list(os.getloadavg())}
