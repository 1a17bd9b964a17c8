"""The settings of policy learning: the methods (`METHODS`, each with the forward-model variant it learns
through), the worlds a policy unrolls through (`WORLDS`), the schedule and cost (`PolicyTrainConfig`) and
its presets (`TRAIN_PRESETS`: tiny, cpu, paper).  The methods, the worlds and the imitation warm start
are described in ppuu.train.mpur's docstring (the unrolls and costs), the schedule in ppuu.train.policy's
(the loop).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from ppuu.control.catalog import fm_variants
from ppuu.costs import KmCostConfig
from ppuu.models.config import config_from_dict
from ppuu.units import ACTION_MEAN, ACTION_STD

WORLDS = ("model", "logged", "warped-dfm-km", "warped-logged")
"""What a policy unrolls through (PolicyTrainConfig.world; module docstring)."""
WORLD_METHOD = {"logged": "dfm-km-pl", "warped-dfm-km": "cfm-km-pl", "warped-logged": "cfm-km-pl"}
"""The one method each world but "model" (every method's) trains."""
WARPED_WORLDS = ("warped-dfm-km", "warped-logged")
"""The worlds resampled to the ego's KM pose (ppuu.train.warped_world)."""
LOGGED_WORLDS = ("logged", "warped-logged")
"""The worlds read off the log: their source must be a `LoggedWorldSource`."""

FM_VARIANT = fm_variants()
"""The forward-model variant each policy method learns through (ppuu.control.catalog)."""
METHODS = tuple(FM_VARIANT)
"""The learned-policy methods (ppuu.control.catalog's policies)."""


@dataclass(frozen=True)
class PolicyTrainConfig:
    """Schedule and cost of policy learning (defaults: the paper preset)."""

    batch_size: int = 6
    """Samples per step (PPUU: 6; the paper's CFM-KM PL: 10)."""
    n_pred: int = 30
    """Unrolled steps T [frames of 0.1 s] (PPUU: 30)."""
    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4)."""
    lr_decay_at: float = 0.7
    """Fraction of the run (steps, or the time budget) after which the lr is multiplied by lr_decay."""
    lr_decay: float = 0.1
    """Factor of that drop (paper: /10 after 70 %)."""
    grad_clip: float = 50.0
    """Gradient-norm clip (PPUU: 50)."""
    steps: int = 70_000
    """Optimisation steps (paper: 70k); a time budget may end the run earlier."""
    val_every: int = 5000
    """Validate and checkpoint every this many steps."""
    val_samples: int = 32
    """Samples of the fixed validation batch (val split)."""
    gamma: float = 0.99
    """Per-step discount of the costs: step t (0-based) weighted gamma^(t+1)."""
    lambda_lane: float = 0.2
    """Weight of C_lane (PPUU: 0.2)."""
    lambda_offroad: float = -1.0
    """Weight of C_offroad; < 0: the method's default (cfm-pl 0, cfm-km-pl 1.0)."""
    u_reg: float = 0.05
    """Weight of the uncertainty regulariser (PPUU: 0.05; 0 disables it).  Not used by dfm-km-pl."""
    u_hinge: float = 0.5
    """Hinge of the z-scored variances (PPUU: 0.5)."""
    n_models: int = 10
    """MC-dropout samples of the regulariser (PPUU: 10)."""
    u_stats_batches: int = 50
    """Batches of expert actions the variance statistics are estimated on (PPUU: 50)."""
    action_mean: tuple[float, float] = ACTION_MEAN
    """Mean of (a0 [m/s^2], a1 [rad/s]) the policy's outputs are un-normalised with."""
    action_std: tuple[float, float] = ACTION_STD
    """Std of the same; the +-3 std clamp bounds the executed action to +-3 m/s^2, +-0.15 rad/s.  The
    DFM-KM MPC's scale (ppuu.mpc: chosen, not fitted): the learning data's own std (0.33 m/s^2, 0.012
    rad/s) would cap braking at 1 m/s^2 and the turn at 0.035 rad/s - no escape from a braking leader.
    Empty: the forward model's (the dataset's) statistics, as PPUU."""
    clip_weight: float = 1.0
    """Weight of the clip penalty mean(relu(|a_n| - 3)^2).  The unroll executes the clamped action (what
    the controller executes); the clamp has no gradient outside +-3, the penalty brings the raw output
    back inside, where it has.  Without it the KM methods' raw outputs ran away (to ~300 std within 300
    steps: an ego accelerated out of the raster has no mask over any obstacle)."""
    km_cost: KmCostConfig = field(default_factory=KmCostConfig)
    """C^km of dfm-km-pl (the DFM-KM MPC's weights 91.2 / 2.88 / 3.06 / 0.1 / 0.001)."""
    imitation_steps: int = 0
    """Steps of behaviour cloning before MPUR (module docstring; 0: none, as PPUU).  They count in
    `steps` and in the time budget."""
    world: str = "model"
    """What the policy unrolls through (`WORLDS`, module docstring): "model" (the method's frozen forward
    model; dfm-km-pl: the DFM-KM's frames around the zero-action reference poses), "logged" (dfm-km-pl:
    the log's other cars rendered at the policy's own KM poses, ppuu.train.logged_world), "warped-dfm-km"
    or "warped-logged" (cfm-km-pl: the DFM-KM's or the log's reference-pose frames resampled to its KM
    pose, ppuu.train.warped_world).  The logged ones need a `LoggedWorldSource`."""
    anchor_weight: float = 0.0
    """Weight of the behaviour-cloning anchor kept in the MPUR loss: the imitation error of the first
    unrolled action (ppuu.train.logged_world; 0: none, as PPUU)."""

    def __post_init__(self):
        if self.imitation_steps < 0:
            raise ValueError("PolicyTrainConfig: imitation_steps must be >= 0")
        if min(self.batch_size, self.n_pred, self.steps, self.val_every, self.val_samples) < 1:
            raise ValueError("PolicyTrainConfig: batch_size, n_pred, steps, val_every and val_samples must "
                             "be >= 1")
        if self.n_models < 2 or self.u_stats_batches < 1:
            raise ValueError("PolicyTrainConfig: n_models must be >= 2 (a variance), u_stats_batches >= 1")
        if self.action_std and (len(self.action_std) != 2 or len(self.action_mean) != 2
                                or min(self.action_std) <= 0):
            raise ValueError("PolicyTrainConfig.action_mean/std: two values each, std > 0 (or both empty)")
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.lr_decay_at <= 1.0 or not self.lr > 0:
            raise ValueError("PolicyTrainConfig: gamma in (0, 1], lr_decay_at in [0, 1], lr > 0")
        if self.world not in WORLDS or self.anchor_weight < 0:
            raise ValueError(f"PolicyTrainConfig: world must be one of {WORLDS}, anchor_weight >= 0")

    def offroad_weight(self, method: str) -> float:
        if self.lambda_offroad >= 0:
            return self.lambda_offroad
        return 0.0 if method == "cfm-pl" else 1.0

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> PolicyTrainConfig:
        d = dict(d)
        for k in ("action_mean", "action_std"):
            if isinstance(d.get(k), list):
                d[k] = tuple(d[k])
        if isinstance(d.get("km_cost"), dict):
            raw = dict(d["km_cost"])
            raw.pop("raster", None)  # the default geometry (not an option)
            d["km_cost"] = KmCostConfig(**raw)
        return config_from_dict(PolicyTrainConfig, d, "policy training config")


TRAIN_PRESETS: dict[str, PolicyTrainConfig] = {
    "tiny": PolicyTrainConfig(batch_size=2, n_pred=3, lr=1e-3, steps=12, val_every=6, val_samples=2,
                              n_models=2, u_stats_batches=2),
    # Sized by measurement on the shared 2-core machine (docs/policies.md): ~1-3 s per step at batch 8,
    # T = 15 with the cpu forward models, so a run of a few minutes is a few hundred steps; the lr is
    # raised from the paper's 1e-4 (tuned for 70k steps) for a ~200x shorter run, with the same /10
    # after 70 %.  The regulariser uses 3 dropout samples instead of 10 (its cost is n_models unrolls).
    "cpu": PolicyTrainConfig(batch_size=8, n_pred=15, lr=1e-3, steps=100_000, val_every=50, val_samples=16,
                             n_models=3, u_stats_batches=4),
    "paper": PolicyTrainConfig(),
}


def train_config(preset: str, **overrides) -> PolicyTrainConfig:
    if preset not in TRAIN_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; available: {', '.join(TRAIN_PRESETS)}")
    return replace(TRAIN_PRESETS[preset], **overrides)


def check_world(method: str, world: str) -> None:
    """Refuse (ValueError, one line) a world the method does not train through (`WORLD_METHOD`)."""
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}; one of {', '.join(WORLDS)}")
    want = WORLD_METHOD.get(world)
    if want is not None and method != want:
        raise ValueError(f"the {world} world trains {want} only, not {method}")


def world_fm_variant(method: str, world: str) -> str:
    """The forward-model variant a method learns through in a world: the warped DFM-KM predicts with a
    dfm-km model; every other world takes the method's own (in warped-logged only its normaliser, which
    becomes the policy's, is used)."""
    return "dfm-km" if world == "warped-dfm-km" else FM_VARIANT[method]
