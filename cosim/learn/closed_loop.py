"""Closed-loop validation of a policy while it trains: a few val-split egos driven in the co-simulation.

The open-loop validation of `ppuu.train.policy` (the cost of a fixed val batch under the frozen forward
model) says how well the policy exploits the model; whether it can drive is only seen in the
co-simulation, where its own actions decide the frames it sees next.  `ClosedLoopValidator` is the
`callback` of `ppuu.train.policy.train_policy` (ppuu never imports cosim):

    validator = ClosedLoopValidator("cfm-km-pl", ClosedLoopConfig(episodes=6, every=200))
    train_policy(..., callback=validator)      # -> closed_loop_success, _failure, ... in val.csv's extra

Egos come from the **val** split (`cosim.learn.egos.split_egos`): the test egos of the crash tables stay
unseen by every choice made during training.  The policy is written to a temporary checkpoint and driven
by the same `ppuu.control.policy.PolicyController` that evaluation uses, so the numbers mean what the crash
tables' numbers mean, on shorter episodes (`max_steps`; an episode still running at the cap counts as a
timeout, neither success nor failure).  Deterministic: replay traffic and a deterministic policy give the
same outcomes for the same weights.

*Expert shadow* (`shadow=True`): the expert drives the same egos and the policy only watches, acting on
every observation the expert sees; the gap between the two actions is behaviour cloning's open-loop error
on the simulator's own observations.  Its mean longitudinal part (`shadow_accel_bias`, m/s^2) matters most
in replay: logged followers do not react, so an ego that brakes 0.05 m/s^2 more than its log loses
~1 m/s in 20 s and is run into from behind.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from itertools import zip_longest
from pathlib import Path

import numpy as np

from cosim.errors import InputError
from cosim.runtime.episode import Episode, EpisodeConfig
from cosim.runtime.results import EpisodeKey, EpisodeResult
from cosim.runtime.specs import ControllerSpec

FAILURES = ("collision", "off_road")
TIMEOUTS = ("timeout", "log_exhausted")
"""Neither success nor failure: cut at the step cap, or the log ran out first (as `cosim.eval.tables.TIMEOUTS`
and `cosim.eval.reporting.rates` count them: at a step cap only collisions and off-road are failures)."""


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Which episodes a closed-loop validation drives, and how often."""

    episodes: int = 6
    """Val egos, spread evenly over the slots (at least one per slot)."""
    max_steps: int = 300
    """Controlled steps per episode (30 s; a full I-80 episode is 40-100 s)."""
    every: int = 200
    """Run at training steps that are multiples of this (and at the end); 0: only at the end."""
    traffic: str = "replay"
    """Traffic around the ego (any `--traffic` mix)."""
    seed: int = 0
    """Episode seed (SUMO, traffic assignment)."""
    egos_file: str = ""
    """The ego list whose recordings and split settings are used ('': the committed test-ego list)."""
    data: str = ""
    """Directory of that list's trajectories files ('': the recordings, recorded on first use)."""
    shadow: bool = False
    """Also measure the policy's actions along the expert's own drive (module docstring)."""
    protocol: str = "strict"
    """Evaluation protocol of the episodes (`cosim.runtime.protocols`; 'ppuu': the paper's take-over and
    success line, ~200 m of road, so a 30 s cap covers most episodes)."""

    def __post_init__(self):
        if self.episodes < 1 or self.max_steps < 1 or self.every < 0:
            raise InputError("closed-loop validation: episodes and max_steps must be >= 1, every >= 0")
        from cosim.runtime.protocols import check_protocol

        check_protocol(self.protocol, "closed-loop validation: protocol")


def summarise(results: list[EpisodeResult]) -> dict:
    """Fractions of the outcomes (success, failure = collision or off-road, timeout = the step cap or the
    end of the log, `TIMEOUTS`) and the mean distance driven [m]; an errored episode is counted and named,
    never silently dropped.  Every outcome but an error is in exactly one of success, failure, timeout."""
    n = len(results)
    out = {
        "closed_loop_episodes": n,
        "closed_loop_success": sum(r.outcome == "success" for r in results) / n,
        "closed_loop_failure": sum(r.outcome in FAILURES for r in results) / n,
        "closed_loop_collision": sum(r.outcome == "collision" for r in results) / n,
        "closed_loop_off_road": sum(r.outcome == "off_road" for r in results) / n,
        "closed_loop_timeout": sum(r.outcome in TIMEOUTS for r in results) / n,
        "closed_loop_distance_m": sum(r.distance_m for r in results) / n,
    }
    errors = [r.error for r in results if r.outcome == "error"]
    if errors:
        out["closed_loop_errors"] = errors
    return out


class ClosedLoopValidator:
    """Drives the policy under training on the configured val egos (module docstring)."""

    def __init__(self, method: str, config: ClosedLoopConfig = ClosedLoopConfig()) -> None:
        from cosim.learn.egos import DEFAULT_PATH, EgoList, split_egos
        from cosim.runtime import specs
        from cosim.runtime.world import get_world
        from ppuu.control.catalog import names

        if method not in names("policy"):
            raise InputError(f"closed-loop validation: {method!r} is not a policy method "
                             f"({', '.join(names('policy'))})")
        self.method = method
        self.config = config
        self.traffic = specs.parse_traffic(config.traffic)
        n_slots = len(EgoList.load(config.egos_file or DEFAULT_PATH).slots)
        data, egos = split_egos("val", -(-config.episodes // n_slots), config.egos_file or None,
                                config.data or None)
        if not egos:
            raise InputError("closed-loop validation: the val split has no runnable ego")
        self.world = get_world(data)
        # Round-robin over the slots so that any count samples all of them.
        by_slot: dict[str, list] = {}
        for e in egos:
            by_slot.setdefault(e.slot, []).append(e)
        order = [e for turn in zip_longest(*by_slot.values()) for e in turn if e is not None]
        self.egos = order[:config.episodes]
        self.episode_config = EpisodeConfig(max_steps=config.max_steps)

    def due(self, step: int, final: bool) -> bool:
        every = self.config.every
        return final or (every > 0 and step % every == 0)

    def run(self, policy) -> list[EpisodeResult]:
        """Drive `policy` (a `ppuu.models.policy.PolicyNet`) on every ego: a copy of its weights, through a
        temporary checkpoint, so the policy itself (weights, train mode) is never touched."""
        with tempfile.TemporaryDirectory(prefix="closed-loop-") as tmp:
            controller, spec = self._controller(policy, tmp)
            return [Episode(self.world, self._key(ego, spec), controller, self.episode_config).run()
                    for ego in self.egos]

    def _controller(self, policy, tmp: str):
        """(the controller of `policy`'s weights, its spec): the spec names the weights by their hash, as
        an evaluation's key does, so each validation's records say which weights they judged."""
        from ppuu.checkpoint_ref import resolve
        from ppuu.control.policy import PolicyController
        from ppuu.models.policy import save_policy

        path = Path(tmp) / "policy"
        save_policy(path, policy, provenance={"method": self.method})
        ref = resolve("policy", str(path))
        return PolicyController(self.method, ref.path), ControllerSpec(self.method, ref)

    def _key(self, ego, spec: ControllerSpec) -> EpisodeKey:
        from cosim.runtime.keys import episode_key

        return episode_key(self.world, ego.slot, ego.vehicle_id, ego.start_frame, spec, self.traffic,
                           seed=self.config.seed, protocol=self.config.protocol,
                           max_steps=self.episode_config.max_steps)

    def shadow(self, policy) -> dict:
        """The policy's actions against the expert's along the expert's drive of every ego: mean and RMS
        of (policy - expert) per component, pooled over all steps (a0 [m/s^2], a1 [rad/s])."""
        from ppuu.control.baselines import ExpertController

        gaps = []
        with tempfile.TemporaryDirectory(prefix="closed-loop-") as tmp:
            follower = _Shadow(ExpertController(), self._controller(policy, tmp)[0], gaps)
            for ego in self.egos:
                key = self._key(ego, ControllerSpec("expert"))
                result = Episode(self.world, key, follower, self.episode_config).run()
                if result.outcome == "error":
                    raise RuntimeError(f"expert shadow of {ego}: {result.error}")
        d = np.concatenate(gaps)
        bias, rmse = d.mean(0), np.sqrt((d ** 2).mean(0))
        return {"shadow_steps": int(len(d)), "shadow_accel_bias": float(bias[0]),
                "shadow_accel_rmse": float(rmse[0]), "shadow_turn_bias": float(bias[1]),
                "shadow_turn_rmse": float(rmse[1])}

    def __call__(self, step: int, policy, final: bool = False) -> dict:
        if not self.due(step, final):
            return {}
        out = summarise(self.run(policy))
        if self.config.shadow:
            out.update(self.shadow(policy))
        return out


class _Shadow:
    """Drives with `lead` (the expert); `follower` acts on the same observations, unexecuted."""

    def __init__(self, lead, follower, gaps: list) -> None:
        self.lead, self.follower, self.gaps = lead, follower, gaps

    def reset(self, ids=()) -> None:
        self.lead.reset(ids)
        self.follower.reset(ids)

    def act(self, obs) -> np.ndarray:
        a = self.lead.act(obs)
        self.gaps.append(np.asarray(self.follower.act(obs), dtype=np.float64) - a)
        return a

