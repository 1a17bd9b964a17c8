"""Does a world model give the policy the right action gradient?  Each world's proximity-cost gradient
against the truth's, on val samples (issue 18 item 3).

MPUR learns from d(cost)/d(actions) through the world the policy is unrolled in.  For a fixed action
sequence a (B, T, 2) - the log's, or a policy's - this module computes that gradient through each
world and through the *truth*, and reports per world the per-sample cosine with the truth and the
magnitude ratio, over the samples whose truth gradient is non-zero (a car inside the mask somewhere
along the horizon).  Gradients are taken w.r.t. the normalised actions the policies output
(a = mean + std a_n with the policies' scale, std 1 m/s^2 and 0.05 rad/s; ppuu.train.policy_config),
flattened over (T, 2).

**The truth.**  In replay the other cars do not depend on the ego, so the log's own frames seen from
the KM poses s(a) are the true world.  Its gradient is taken the way the logged world takes it
(ppuu.train.logged_world): frame t is rendered (float, unquantised) around the detached KM pose s_t,
and the cost's mask is placed by the non-detached s_t relative to that render pose - C^km's masks
(`ppuu.costs.km_masks`) for the decoupled cost, PPUU's proximity mask moved the same way
(`placed_ppuu_proximity`) for the coupled methods' cost.  At the render pose either equals the cost of
the re-rendered frame, and its derivative is that of sliding the mask over the world instead of the
world under the mask; `finite_difference_check` compares it with central differences of the cost of
frames really re-rendered at perturbed actions.  The truth's code: ppuu.train.gradient_truth.

**The worlds** (`WORLDS`; each with the cost its policy trains on):

* ``cfm`` (CFM PL, paper): the CFM's frames and states from the actions; PPUU proximity at the centre.
* ``cfm-km`` (CFM-KM PL, paper): the CFM-KM's frames conditioned on the KM states; PPUU proximity.
* ``dfm-km`` (DFM-KM PL, the paper's future work): the DFM-KM's frames around the zero-action reference
  poses (no gradient), C^km's proximity masks placed by the KM states relative to those poses.
* ``logged`` (DFM-KM PL ``--world logged``, beyond the paper): the truth's own path with the uint8
  frames of `LoggedScenes.render`, as `ppuu.train.mpur.logged_unroll` trains it (it differs from the
  truth by the quantisation only).
* ``logged-reference`` (beyond the paper): the log's frames at the reference poses, C^km's masks placed
  relative to them - the DFM-KM's path with a perfect prediction.
* ``warped-dfm-km`` (beyond the paper; ppuu.train.warped_world): the DFM-KM's reference-pose frames
  resampled to the KM pose (grid_sample), PPUU proximity at the centre: the coupled methods' cost on a
  world whose ego-dependence is right by construction.
* ``warped-logged`` (beyond the paper): the same with the log's frames at the reference poses, the
  warped world's upper bound.

**Labels** (issue 18's bar): a world whose mean cosine with the truth is <= 0.5 on the samples with a
non-zero truth gradient cannot teach gap keeping; a policy trained through it is *lane-keeping-only*
(its lane and off-road terms are all its world teaches).  `WORLDS` records the measured cosine of each
world on the val split and the label that follows (docs/policies.md, "A true action gradient"); the
tests check that the label is the measurement's and that a measurement on other data agrees wherever
the recorded cosine is clear of the bar.

Command line (one thread; prints the JSON table, `--json` writes it):

    python -m ppuu.train.world_gradient --data /work/data/ds-boxes --samples 64 --horizon 15 \\
        --json docs/data/world-gradient.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field

import torch

from ppuu.costs import KmCostConfig, km_cost
from ppuu.train.gradient_truth import (
    MIN_TRUTH_NORM,
    TRUTH_KINDS,
    Probe,
    action_gradient,
    denormalise,
    discounted,
    finite_difference_check,
    km_states,
    make_probe,
    truth_cost,
)
from ppuu.train.mpur import ppuu_step_costs
from ppuu.train.warped_world import ReferenceFrames, dfm_km_reference, logged_reference

COSINE_BAR = 0.5
"""Issue 18: a world passes when its mean cosine with the truth exceeds this."""


@dataclass(frozen=True)
class WorldSpec:
    """One world a policy may train through, named as the tables name it."""

    name: str
    """Key in the gradient table."""
    cost: str
    """"ppuu" (PPUU proximity at the raster centre, the coupled methods') or "km" (C^km's proximity)."""
    method: str
    """The policy method that trains through it (ppuu.control.catalog)."""
    paper: bool
    """True: the paper's set-up; False: beyond the paper."""
    label: str
    """How the tables name a policy trained through it (says "lane keeping only" where it is)."""
    model: str | None
    """The forward-model variant it needs (None: the log only)."""
    measured_cosine: float
    """Its mean cosine with the truth on the val split (docs/policies.md, "A true action gradient":
    `python -m ppuu.train.world_gradient --data /work/data/ds-boxes --samples 256 --horizon 15`, the
    shipped cpu forward models, the log's actions; docs/data/world-gradient.json); the label follows."""

    @property
    def lane_keeping_only(self) -> bool:
        """Issue 18's label: the measured cosine does not clear COSINE_BAR."""
        return not self.measured_cosine > COSINE_BAR


WORLDS: dict[str, WorldSpec] = {w.name: w for w in (
    WorldSpec("cfm", "ppuu", "cfm-pl", True, "CFM PL (paper; lane keeping only: wrong proximity gradient)",
              "cfm", 0.07),
    WorldSpec("cfm-km", "ppuu", "cfm-km-pl", True,
              "CFM-KM PL (paper; lane keeping only: wrong proximity gradient)", "cfm-km", -0.02),
    WorldSpec("dfm-km", "km", "dfm-km-pl", True, "DFM-KM PL, model world (the paper's future work)", "dfm-km",
              0.93),
    WorldSpec("logged", "km", "dfm-km-pl", False, "DFM-KM PL, logged world (beyond the paper)", None, 1.00),
    WorldSpec("logged-reference", "km", "dfm-km-pl", False,
              "DFM-KM PL, logged frames at the reference poses (beyond the paper)", None, 1.00),
    WorldSpec("warped-dfm-km", "ppuu", "cfm-km-pl", False,
              "CFM-KM PL through the warped DFM-KM (beyond the paper; lane keeping only with the shipped "
              "DFM-KM)", "dfm-km", 0.47),
    WorldSpec("warped-logged", "ppuu", "cfm-km-pl", False,
              "CFM-KM PL through the warped logged frames (upper bound, beyond the paper)", None, 0.78),
)}
"""The worlds measured, in table order."""

CLEAR_MARGIN = 0.2
"""A measured cosine this far from the bar is a clear label (the tests check it on other data too)."""


# ------------------------------------------------------------------------------------------------
# The worlds


@dataclass
class WorldSet:
    """The forward models and the reference-pose frames of one probe (predicted once, as the trainers do).
    Mutable: the reference frames are computed on first use and kept."""

    probe: Probe
    models: dict = field(default_factory=dict)
    """variant ("cfm", "cfm-km", "dfm-km") -> a frozen ForwardModel in eval mode."""
    km_config: KmCostConfig = field(default_factory=KmCostConfig)
    _refs: dict = field(default_factory=dict)

    def available(self) -> list[str]:
        """The worlds of WORLDS whose model is loaded (or needs none)."""
        return [w.name for w in WORLDS.values() if w.model is None or w.model in self.models]

    def reference(self, source: str) -> ReferenceFrames:
        """The T frames around the reference poses: "dfm-km" (the learned model's) or "logged"."""
        if source not in self._refs:
            T, b = self.probe.horizon, self.probe.batch
            if source == "dfm-km":
                self._refs[source] = dfm_km_reference(self.models["dfm-km"], b, T)
            else:
                self._refs[source] = logged_reference(self.probe.scenes, b, T)
        return self._refs[source]

    def cost(self, world: str, actions_n: torch.Tensor) -> torch.Tensor:
        """(B,) the world's proximity cost of the normalised actions (B, T, 2), differentiable w.r.t. them
        along the path its policy trains through (module docstring).  The forward models run in float32
        (as trained); the KM, masks and warps in the actions' dtype."""
        b = self.probe.batch
        sizes = b.car_sizes
        spec = WORLDS[world]
        if world in ("cfm", "cfm-km"):
            fm = self.models[world]
            a32 = actions_n.to(torch.float32)
            if world == "cfm":
                r = fm.unroll(b.context_images, b.context_states, actions=denormalise(a32))
            else:
                r = fm.unroll(b.context_images, b.context_states, km_states=km_states(self.probe, a32))
            return discounted(ppuu_step_costs(r.images, r.states, sizes)["proximity"])
        s = km_states(self.probe, actions_n)
        sz = sizes.to(s.dtype)
        if world == "logged":
            frames = torch.stack([self.probe.scenes.render(t, s[:, t]) for t in range(s.shape[1])], 1)
            return km_cost(s, s.detach(), frames.to(s.dtype), sz[:, 0], sz[:, 1], actions_n,
                           self.km_config)["proximity"]
        if spec.cost == "km":
            ref = self.reference("dfm-km" if world == "dfm-km" else "logged")
            return km_cost(s, ref.ref_states.to(s.dtype), ref.frames.to(s.dtype), sz[:, 0], sz[:, 1],
                           actions_n, self.km_config)["proximity"]
        ref = self.reference("dfm-km" if world == "warped-dfm-km" else "logged")
        frames = ReferenceFrames(ref.frames.to(s.dtype), ref.ref_states.to(s.dtype), ref.lengths.to(s.dtype),
                                 ref.source).all(s)
        return discounted(ppuu_step_costs(frames, s, sz)["proximity"])


def compare(g: torch.Tensor, g_true: torch.Tensor, min_norm: float = MIN_TRUTH_NORM) -> dict:
    """Per-sample cosine and magnitude ratio of gradients (B, T, 2) against the truth's, over the samples
    whose truth norm exceeds min_norm; also the mean cosines of the acceleration and the turn parts
    alone, each over the samples whose truth has that part (PPUU's mask is flat across the ego's width,
    so a car in the ego's own lane gives no turn gradient at all)."""
    tiny = 1e-30

    def cos(a, b):
        return (a * b).sum(1) / (a.norm(dim=1) * b.norm(dim=1) + tiny)

    def part_mean(k: int) -> tuple[float, int]:
        a, b = g[..., k], g_true[..., k]
        has = b.norm(dim=1) > min_norm
        return (float(cos(a, b)[has].mean()) if bool(has.any()) else math.nan), int(has.sum())

    gf, tf = g.flatten(1), g_true.flatten(1)
    tn = tf.norm(dim=1)
    keep = tn > min_norm
    n = int(keep.sum())
    c = cos(gf, tf)[keep]
    ratio = (gf.norm(dim=1) / (tn + tiny))[keep]
    (acc, n_acc), (turn, n_turn) = part_mean(0), part_mean(1)
    out = {"samples": len(g), "nonzero": n, "accel_cosine_mean": acc, "accel_samples": n_acc,
           "turn_cosine_mean": turn, "turn_samples": n_turn}
    if n == 0:
        return {**out, "cosine_mean": math.nan, "cosine_median": math.nan, "positive_fraction": math.nan,
                "ratio_median": math.nan, "cosines": []}
    return {**out, "cosine_mean": float(c.mean()), "cosine_median": float(c.median()),
            "positive_fraction": float((c > 0).double().mean()), "ratio_median": float(ratio.median()),
            "cosines": [round(float(v), 4) for v in c]}


def gradient_table(worlds: WorldSet, names: list[str] | None = None) -> dict:
    """Each world's gradient against the truth of its cost kind (`compare`), with its label
    ("lane_keeping_only": measured mean cosine <= COSINE_BAR, "declared": what WORLDS says)."""
    probe = worlds.probe
    names = worlds.available() if names is None else names
    truth = {k: action_gradient(lambda a, k=k: truth_cost(probe, a, k, worlds.km_config), probe.actions_n)
             for k in sorted({WORLDS[n].cost for n in names})}
    out = {"samples": len(probe), "horizon": probe.horizon, "actions": probe.source, "cosine_bar": COSINE_BAR,
           "truth": {k: {"nonzero": int((g.flatten(1).norm(dim=1) > MIN_TRUTH_NORM).sum()),
                         "norm_median": float(g.flatten(1).norm(dim=1).median())} for k, g in truth.items()},
           "worlds": {}}
    for name in names:
        spec = WORLDS[name]
        g = action_gradient(lambda a, name=name: worlds.cost(name, a), probe.actions_n)
        row = compare(g, truth[spec.cost])
        measured = not (row["cosine_mean"] > COSINE_BAR)
        out["worlds"][name] = {"label": spec.label, "method": spec.method, "cost": spec.cost,
                               "paper": spec.paper, **row, "lane_keeping_only": measured,
                               "declared_lane_keeping_only": spec.lane_keeping_only,
                               "declared_cosine": spec.measured_cosine}
    return out


# ------------------------------------------------------------------------------------------------
# Command line


def load_worlds(probe: Probe, models: dict[str, str]) -> WorldSet:
    """A WorldSet with the forward models of `models` (variant -> checkpoint path or shipped name)."""
    from pathlib import Path

    from ppuu.models import load_forward_model, shipped_checkpoint

    loaded = {}
    for variant, where in models.items():
        path = where if Path(where).with_suffix(".safetensors").exists() or Path(where).exists() \
            else shipped_checkpoint(where)
        fm = load_forward_model(path).eval()
        if fm.config.variant != variant:
            raise ValueError(f"{where}: a {fm.config.variant} model, not a {variant} one")
        for p in fm.parameters():
            p.requires_grad_(False)
        loaded[variant] = fm
    return WorldSet(probe, loaded)


SHIPPED_MODELS = {"cfm": "cfm-cpu", "cfm-km": "cfm-km-cpu", "dfm-km": "dfm-km-cpu"}
"""The forward models the shipped policies trained through (ppuu/assets/forward)."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ppuu.train.world_gradient", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="a dataset directory (boxes-only builds suffice)")
    p.add_argument("--samples", type=int, default=64, help="val samples (frame-uniform, max drift 0.5 m)")
    p.add_argument("--horizon", type=int, default=15, help="T unrolled steps (the cpu preset's 15)")
    p.add_argument("--seed", type=int, default=0, help="seed of the val samples")
    p.add_argument("--policy", default=None, help="differentiate at this policy's actions (a checkpoint) "
                   "unrolled in the logged world, instead of the log's")
    p.add_argument("--model", action="append", default=[], help="VARIANT=CHECKPOINT (repeatable; default "
                   "the shipped cpu models)")
    p.add_argument("--fd-eps", type=float, default=None, help="finite-difference step (normalised actions; "
                   "default FD_EPS of the cost)")
    p.add_argument("--fd-samples", type=int, default=8, help="samples of the finite-difference check")
    p.add_argument("--json", default=None, help="also write the table here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from ppuu.dataset import open_dataset

    models = dict(SHIPPED_MODELS)
    for spec in args.model:
        k, sep, v = spec.partition("=")
        if not sep or k not in SHIPPED_MODELS:
            p.error(f"--model {spec!r}: VARIANT=CHECKPOINT with VARIANT one of {', '.join(SHIPPED_MODELS)}")
        models[k] = v
    ds = open_dataset(args.data)
    policy = None
    if args.policy is not None:
        from ppuu.models.policy import load_policy

        policy = load_policy(args.policy)
    probe = make_probe(ds, args.samples, args.horizon, args.seed, policy)
    worlds = load_worlds(probe, models)
    table = gradient_table(worlds)
    table.update({"data": str(ds.root), "seed": args.seed, "models": models, "policy": args.policy})
    table["finite_differences"] = {k: finite_difference_check(probe, k, args.fd_eps, samples=args.fd_samples)
                                   for k in TRUTH_KINDS}
    text = json.dumps(_json_safe(table), indent=1, allow_nan=False)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


def _json_safe(obj):
    """NaN (no sample to average over) -> null, so the table is strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def summary_rows(table: dict) -> list[str]:
    """Markdown rows of a gradient table (as `gradient_table` returns it, or its JSON): world, cost,
    samples, mean / median cosine, accel / turn cosine, magnitude ratio, label."""

    def f(x, spec=".2f"):
        return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)

    rows = ["| world | cost | samples (non-zero truth) | cosine mean / median | accel / turn cosine | "
            "magnitude ratio (median) | lane keeping only |", "|---|---|---:|---:|---:|---:|---|"]
    for name, r in table["worlds"].items():
        rows.append(f"| {name} | {r['cost']} | {r['samples']} ({r['nonzero']}) | {f(r['cosine_mean'])} / "
                    f"{f(r['cosine_median'])} | {f(r['accel_cosine_mean'])} / {f(r['turn_cosine_mean'])} | "
                    f"{f(r['ratio_median'], '.3g')} | {'yes' if r['lane_keeping_only'] else 'no'} |")
    return rows


if __name__ == "__main__":
    sys.exit(main())
