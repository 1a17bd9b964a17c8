"""The DFM-KM MPC optimiser (paper: algorithm "DFM-KM MPC", appendix "Implementation details").

Given the ego state s_0, the T environment frames predicted once for a fixed reference trajectory
r_1..r_T (the environment predictor, written elsewhere, supplies them) and the ego's size, the planner
minimises the paper's C^km (`ppuu.costs`) over the action sequence by plain gradient descent:

    z <- 0 (physical zero action; or, with warm_start, the previous plan shifted by one step)
    N times:   s_1..s_T = KM rollout of s_0 under a = mean + std * z      (closed form)
               J = C^km(s, r, frames, z)
               g = dJ/dz, scaled so that max |g| <= 1 (inf-norm clip, per ego)
               z <- z - lr * g
    return a = mean + std * clamp(z, -3, 3); the caller executes a_1 and re-plans.

Defaults: T = 30, N = 27, lr = 0.48, the paper's weights 91.2 / 2.88 / 3.06 / 0.1 / 0.001, gamma 0.99.

*Action normalisation.*  The optimisation runs on z-scored actions z = (a - mean) / std, as the
reference implementation does, so that one learning rate and one clip serve an acceleration of
~1 m/s^2 and a turning strength of ~0.05 rad/s alike; the jerk term is measured in z too.  The
defaults (mean 0, std 1.0 m/s^2 and 0.05 rad/s) are placeholders until dataset statistics replace
them.  The returned plan is clamped to +-3 std (PPUU's policies and bprop planner clamp the same way),
which bounds it to +-3 m/s^2 and +-0.15 rad/s with the defaults; the inner optimisation is unbounded.
Gradient descent is the paper's plain step (the reference fork defaults to Adam); the clip is the
reference's inf-norm clip at 1.

*Speed.*  A straightforward autograd loop over 30 x 117 x 24 masks costs ~0.5 s per planning step on
one CPU thread (reference/cpu-cost-model.md).  `SparseKmObjective` evaluates the same C^km (equal to
`ppuu.costs.km_cost` to float precision, tested in float64) in a few fused tensor ops per iteration:

- the frames do not change across iterations, so their non-zero pixels are extracted once per plan
  into padded per-(ego, step) lists: offsets [f, l] in metres from the reference centre, the channel
  values^p and, for vehicle pixels, the flat-nose floor w/2 of |B_2|;
- per iteration the pose of each step becomes a 3x2 matrix, B = [f, l, -1] @ [[c, -s], [s, c],
  [e1, e2]] is one batched matmul, and the masks and their derivative w.r.t. B are elementwise;
- the derivative w.r.t. the pose matrix is a second matmul, chained by hand through the pose to the
  KM states and, through the closed-form KM (cumulative sums = triangular matmuls), to z;
- the normaliser Z factors into a speed-dependent part applied per step after the pixel sums, and
  a per-ego part folded into the pixel weights.

No autograd runs in the loop.  The `autograd` backend (kinematics.rollout + km_cost + torch.autograd)
is the slow reference.  Large batches are split into chunks of egos whose padded pixel lists stay
cache-sized; egos are independent, so chunking does not change the plan.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ppuu import kinematics
from ppuu.costs import (
    KM_TERMS,
    KmCostConfig,
    check_frames,
    discount_weights,
    jerk_cost,
    km_cost,
)
from ppuu.raster_spec import CH_LANES, CH_OFFROAD, CH_VEHICLES

@dataclass(frozen=True)
class DfmKmMpcConfig:
    """Hyper-parameters of the DFM-KM MPC (paper appendix) and of its implementation."""

    horizon: int = 30
    """Planning horizon T [steps of dt]; the frames must cover it."""
    iterations: int = 27
    """Gradient-descent iterations N per planning step."""
    lr: float = 0.48
    """Learning rate of the plain gradient step, in z-scored action units."""
    cost: KmCostConfig = field(default_factory=KmCostConfig)
    """C^km weights (91.2 / 2.88 / 3.06 / 0.1 / 0.001), mask exponent, discount gamma = 0.99."""
    grad_clip: float = 1.0
    """Inf-norm clip of each ego's gradient per iteration (scaled so max |g| <= clip); inf disables."""
    warm_start: bool = False
    """Start from the previous plan shifted by one step (zero action appended) instead of zeros."""
    action_mean: tuple[float, float] = (0.0, 0.0)
    """Mean of (a0 [m/s^2], a1 [rad/s]) for the z-scoring (placeholder for dataset statistics)."""
    action_std: tuple[float, float] = (1.0, 0.05)
    """Std of (a0 [m/s^2], a1 [rad/s]) for the z-scoring (placeholder for dataset statistics)."""
    action_clip: float = 3.0
    """The returned plan is clamped to mean +- action_clip * std."""
    dt: float = kinematics.DT
    """Time step [s]."""
    backend: str = "sparse"
    """'sparse' (hand-written gradient at the non-zero pixels) or 'autograd' (slow reference)."""
    chunk_pixels: int = 1 << 17
    """Target size (steps x padded pixels) of one chunk of egos optimised together."""

    def __post_init__(self):
        if self.horizon < 2 or self.iterations < 0:
            raise ValueError(
                f"DfmKmMpcConfig: horizon must be >= 2 and iterations >= 0, got {self.horizon}, "
                f"{self.iterations}"
            )
        if not self.lr > 0 or not self.grad_clip > 0 or not self.action_clip > 0:
            raise ValueError("DfmKmMpcConfig: lr, grad_clip and action_clip must be > 0")
        if len(self.action_mean) != 2 or len(self.action_std) != 2 or min(self.action_std) <= 0:
            raise ValueError(
                f"DfmKmMpcConfig.action_mean/std: expected two values, std > 0, got "
                f"{self.action_mean}, {self.action_std}"
            )
        if self.backend not in ("sparse", "autograd"):
            raise ValueError(f"DfmKmMpcConfig.backend: 'sparse' or 'autograd', got {self.backend!r}")


@dataclass(frozen=True)
class PlanResult:
    """One planning step for B egos."""

    actions: torch.Tensor
    """(B, T, 2) the optimised plan in physical units (a0 [m/s^2], a1 [rad/s]), clamped."""
    first: torch.Tensor
    """(B, 2) the action to execute now (actions[:, 0])."""
    cost: torch.Tensor
    """(B,) C^km total of the returned plan."""
    terms: dict[str, torch.Tensor]
    """Raw (unweighted) C^km terms of the returned plan, each (B,), keyed as ppuu.costs.KM_TERMS."""
    states: torch.Tensor
    """(B, T, 5) KM states after each planned action [world frame]."""


# ------------------------------------------------------------------------------------------------
# The sparse C^km with its analytic gradient


class SparseKmObjective:
    """C^km of a plan as a function of its z-scored actions, at the frames' non-zero pixels only.

    Built once per planning step from ego_states (B, 5), ref_states (B, T, 5), frames
    (B, T, 3|4, rows, cols) in [0, 1] and lengths, widths (B,) [m] (CPU tensors; the computation
    runs in ego_states' dtype); then `grad(z)` returns dJ/dz and `terms(z)` the raw terms and the
    total, for z-scored plans z (B, 2, T) (channel-major, so that the cumulative sums of the
    closed-form KM are matmuls along the last axis).  Equal to kinematics.rollout followed by
    costs.km_cost (tested in float64).

    Per step s = (ego, t) the pixels are "entries" e of a padded list of length P: one per non-zero
    lane/off-road pixel (mask M^side) and one per non-zero vehicle pixel (mask M^car, whose lateral
    factor is capped at 1).  With the scaled pose matrix W_s (2, 3) = [[kx c, kx s, kx e1],
    [-ky s, ky c, ky e2]] and [f, l, -1] the entry's offsets [m] from the reference centre,

        b = W_s [f, l, -1]^T = (kx B_1, ky B_2),   r = (d_x kx - |b_1|, d_y ky - |b_2|)^+,
        m = r_x min(r_y, cap),   cost_s = sum_e w_e m^alpha / I_x(s)

    (kx = 1/(d_x - l/2), ky = 1/(d_y - w/2), cap = 1 for vehicle entries and inf otherwise, w_e the
    entry's weighted channel values), so dcost_s/dW_s = -(1/I_x) sum_e sign(b) dcost/dr [f, l, -1]
    is a second batched matmul.  The pixel-sized work runs in torch on buffers allocated once; the
    per-step chain (T x a few numbers per ego) runs in NumPy, whose per-call overhead is ~3x lower.
    """

    def __init__(
        self,
        ego_states: torch.Tensor,
        ref_states: torch.Tensor,
        frames: torch.Tensor,
        lengths: torch.Tensor,
        widths: torch.Tensor,
        cost: KmCostConfig,
        action_mean: torch.Tensor,
        action_std: torch.Tensor,
        dt: float,
    ):
        tdtype = ego_states.dtype
        dtype = np.float64 if tdtype == torch.float64 else np.float32
        B, T = ref_states.shape[:2]
        self.cfg, self.B, self.T, self.dt = cost, B, T, dt
        self.tdtype, self.dtype = tdtype, dtype
        self.alpha = float(cost.alpha)

        def arr(t):
            return t.detach().to(torch.float64).cpu().numpy().astype(dtype)

        ego = arr(ego_states)
        lengths_np, widths_np = arr(lengths).reshape(B), arr(widths).reshape(B)
        std = arr(action_std).reshape(1, 2, 1)
        self.std = std
        self.std_dt = std * dt
        self.mean_dt = arr(action_mean).reshape(1, 2, 1) * dt
        self.half_l = (lengths_np / 2)[:, None]  # (B, 1)
        self.len_b = lengths_np[:, None]
        # Positions are kept relative to the ego's start (float32 precision at x ~ 500 m).
        theta0 = np.arctan2(ego[:, 3], ego[:, 2])
        self.base = np.stack([ego[:, 4], theta0], axis=1)[:, :, None]  # (B, 2, 1): v0, theta0
        ref = ref_states.detach().to(torch.float64).cpu().numpy()
        ur = ref[..., 2:4] / np.linalg.norm(ref[..., 2:4], axis=-1, keepdims=True)
        self.theta_r = np.arctan2(ur[..., 1], ur[..., 0]).astype(dtype)  # (B, T)
        cr = ref[..., 0:2] + lengths_np[:, None, None] / 2 * ur - ego[:, None, 0:2]
        self.cr = np.ascontiguousarray(cr.transpose(0, 2, 1)).astype(dtype)  # (B, 2, T)
        # x @ tri_up = cumsum along the last axis; g @ tri_inc = reverse inclusive cumsum,
        # g @ tri_strict = reverse exclusive cumsum.
        ones = np.ones((T, T), dtype=dtype)
        self.tri_up_dt = np.triu(ones) * dtype(dt)
        self.tri_inc = np.tril(ones)
        self.tri_strict = np.tril(ones, -1)
        diff = np.eye(T, dtype=dtype)[1:] - np.eye(T, dtype=dtype)[:-1]
        self.jerk_mat = (2.0 * cost.jerk_weight / T) * (diff.T @ diff)  # d(w_j C_jerk)/dz = z @ this
        dest = np.zeros((2, T), dtype=dtype)
        dest[0, :] = -cost.destination_weight  # d(-w_d x_{T-1})/dx_k, reverse-cumsummed
        dest[0, 0] += cost.destination_weight  # d(+w_d x_0)/dx_0
        self.dest_grad = dest
        # Lateral mask constants per ego (d_y does not depend on the speed).
        dy = widths_np / 2 + cost.lane_width
        ky = 1.0 / (dy - widths_np / 2)
        self.ky, self.neg_ky = ky[:, None], -ky[:, None]
        # Pose matrices and d k, shared with torch (the pixel-sized work) without copies.
        self.w_np = np.zeros((B, T, 2, 3), dtype=dtype)
        self.dk_np = np.zeros((B, T, 2, 1), dtype=dtype)
        self.dk_np[:, :, 1, 0] = (dy * ky)[:, None]
        self.h_np = np.zeros((B, T, 2, 3), dtype=dtype)
        self.w_t = torch.from_numpy(self.w_np).view(B * T, 2, 3)
        self.dk_t = torch.from_numpy(self.dk_np).view(B * T, 2, 1)
        self.h_t = torch.from_numpy(self.h_np).view(B * T, 2, 3)
        self._extract(frames)
        a = self.alpha
        disc = discount_weights(T, cost.gamma, dtype=torch.float64).numpy()  # (T,)
        if cost.normalise:
            iy_side = 2 * dy ** (a + 1) / ((a + 1) * (dy - widths_np / 2) ** a)
            iy_car = 2 * (widths_np / 2 + (dy - widths_np / 2) / (a + 1))
            group = np.stack([iy_car, iy_side, iy_side], axis=1) / cost.raster.pixel**2  # (B, 3)
        else:
            group = np.ones((B, 3))
        # term_scale (S, 3, 1): k gamma^(t+1) / T / (I_y / pixel^2); the speed-dependent 1/I_x is
        # applied per step after the pixel sums.
        term_scale = cost.mask_scale * disc[None, :, None] / group[:, None, :]
        self.term_scale = torch.from_numpy(term_scale.reshape(B * T, 3, 1).astype(dtype))
        w = torch.tensor([cost.proximity_weight, cost.lane_weight, cost.offroad_weight], dtype=tdtype)
        self.grad_weight = a * (self.values * (self.term_scale * w.reshape(1, 3, 1))).sum(1)  # (S, P)

    def _extract(self, frames):
        """Non-zero pixels of each frame into padded per-step entry lists (S, ., P)."""
        spec, tdtype = self.cfg.raster, self.tdtype
        S, RC = self.B * self.T, spec.rows * spec.cols
        img = frames[:, :, :3].to(tdtype).reshape(S, 3, RC).clamp_min(0.0)
        lanes, veh, off = img[:, CH_LANES], img[:, CH_VEHICLES], img[:, CH_OFFROAD]
        # Entries 0..RC-1: lane/off-road pixels, RC..2RC-1: vehicle pixels, 2RC: a zero dummy.
        occ = torch.cat([(lanes + off) > 0, veh > 0], dim=1)  # (S, 2RC)
        counts = occ.sum(1)
        P = max(int(counts.max()), 1)
        rank = torch.cumsum(occ, 1) - 1
        rank = torch.where(occ, rank, P)  # unoccupied entries go to a column that is dropped
        entry = torch.full((S, P + 1), 2 * RC, dtype=torch.long)
        entry.scatter_(1, rank, torch.arange(2 * RC).expand(S, 2 * RC))
        entry = entry[:, :P].contiguous()  # (S, P) entry ids; 2RC pads
        fwd, left = spec.pixel_offsets(dtype=tdtype)
        coords = torch.stack(
            [
                fwd[:, None].expand(spec.rows, spec.cols).reshape(RC),
                left[None, :].expand(spec.rows, spec.cols).reshape(RC),
                torch.full((RC,), -1.0, dtype=tdtype),
            ]
        )
        coords = torch.cat([coords, coords, torch.tensor([[0.0], [0.0], [-1.0]], dtype=tdtype)], dim=1)
        self.xy_t = coords.index_select(1, entry.reshape(-1)).reshape(3, S, P).transpose(0, 1).contiguous()
        table = torch.zeros(S, 3, 2 * RC + 1, dtype=tdtype)  # (proximity, lane, offroad) values
        table[:, 1, :RC] = lanes
        table[:, 2, :RC] = off
        table[:, 0, RC : 2 * RC] = veh
        values = torch.gather(table, 2, entry[:, None, :].expand(S, 3, P))
        self.values = values.pow_(self.cfg.image_power)  # (S, 3, P)
        cap = torch.full((2 * RC + 1,), math.inf, dtype=tdtype)
        cap[RC : 2 * RC] = 1.0
        self.cap = cap[entry]  # (S, P): the flat nose of M^car
        self.pixels = int(counts.sum())
        self.padded = P
        self._b = torch.empty(S, 2, P, dtype=tdtype)
        self._r = torch.empty_like(self._b)
        self._ry = torch.empty(S, P, dtype=tdtype)
        self._m = torch.empty_like(self._ry)

    # -- the per-step chain (NumPy) -------------------------------------------------------------

    def _forward(self, z):
        """KM rollout and pose matrices for z (B, 2, T); fills w_np, dk_np; returns the cache."""
        inc = z * self.std_dt + self.mean_dt  # (B, 2, T): a0 dt, a1 dt
        a1dt = inc[:, 1].copy()
        np.arctan(a1dt, out=inc[:, 1])  # heading increments atan(a1 dt)
        after = np.add.accumulate(inc, axis=2) + self.base  # (v, theta) after each step
        before = after - inc
        cb, sb = np.cos(before[:, 1]), np.sin(before[:, 1])
        vel = np.empty_like(before)
        np.multiply(before[:, 0], cb, out=vel[:, 0])
        np.multiply(before[:, 0], sb, out=vel[:, 1])
        pos = vel @ self.tri_up_dt  # (B, 2, T) positions after each step, rel. to the start
        theta, speed = after[:, 1], after[:, 0]
        ca, sa = np.cos(theta), np.sin(theta)
        q = pos - self.cr
        qu = q[:, 0] * ca + q[:, 1] * sa  # (KM rear-centre - reference centre) . u_s
        e1 = qu + self.half_l
        e2 = q[:, 1] * ca - q[:, 0] * sa
        dphi = theta - self.theta_r
        c, s = np.cos(dphi), np.sin(dphi)
        dx = (np.maximum(speed, self.cfg.min_speed) + self.len_b) * self.cfg.safe_time + self.cfg.safe_margin
        kx = 1.0 / (dx - self.half_l)
        w = self.w_np
        np.multiply(kx, c, out=w[:, :, 0, 0])
        np.multiply(kx, s, out=w[:, :, 0, 1])
        np.multiply(kx, e1, out=w[:, :, 0, 2])
        np.multiply(self.neg_ky, s, out=w[:, :, 1, 0])
        np.multiply(self.ky, c, out=w[:, :, 1, 1])
        np.multiply(self.ky, e2, out=w[:, :, 1, 2])
        dxkx = self.dk_np[:, :, 0, 0]
        np.multiply(dx, kx, out=dxkx)
        if self.cfg.normalise:
            a = self.alpha
            inv_ix = ((a + 1) / 2) / (dx * dxkx**a)  # 1 / I_x
        else:
            inv_ix = np.ones_like(dx)
        return a1dt, before, cb, sb, pos, ca, sa, qu, e2, c, s, kx, inv_ix

    def _pixels_grad(self):
        """-dcost/dW into h_np (unnormalised), from the pose matrices in w_np, dk_np."""
        b, r, ry, m = self._b, self._r, self._ry, self._m
        torch.bmm(self.w_t, self.xy_t, out=b)
        torch.abs(b, out=r)
        torch.sub(self.dk_t, r, out=r).clamp_min_(0.0)
        rx, r_y = r[:, 0], r[:, 1]
        torch.minimum(r_y, self.cap, out=ry)
        torch.mul(rx, ry, out=m)
        if self.alpha != 2.0:
            m.pow_(self.alpha - 1.0)
        m.mul_(self.grad_weight)  # alpha w m^(alpha-1) = dcost/dm
        if self.alpha == 1.0:  # m^0 = 1 does not vanish outside the mask: zero the clamped entries
            m.mul_(torch.gt(rx, 0.0, out=torch.empty_like(m)))
            m.mul_(torch.gt(r_y, 0.0, out=torch.empty_like(m)))
        # In place, r becomes dcost/dr: r_y <- dcost/dm 1[r_y < cap] r_x, r_x <- dcost/dm min(r_y, cap).
        torch.lt(r_y, self.cap, out=r_y)
        r_y.mul_(m).mul_(rx)
        torch.mul(m, ry, out=rx)
        torch.copysign(r, b, out=r)  # = -dcost/db (sign of b; r >= 0)
        torch.bmm(r, self.xy_t.transpose(1, 2), out=self.h_t)

    def _grad_np(self, z):
        """dJ/dz (B, 2, T) at z (B, 2, T), NumPy."""
        a1dt, before, cb, sb, pos, ca, sa, qu, e2, c, s, kx, inv_ix = self._forward(z)
        self._pixels_grad()
        h = self.h_np  # (B, T, 2, 3) = -dcost/dW times I_x
        fx, fy = kx * inv_ix, self.ky * inv_ix
        hx0, hx1, hx2 = (h[:, :, 0, k] * fx for k in range(3))
        hy0, hy1, hy2 = (h[:, :, 1, k] * fy for k in range(3))
        # dcost/d(c, s, e1, e2) = -(entries of W's gradient chained through W = (kx, ky) [...]).
        gc = -(hx0 + hy1)
        gs = hy0 - hx1
        ge1, ge2 = -hx2, -hy2
        # To the KM state: e1 = q.u + l/2, e2 = q.n, (c, s) = (cos, sin)(theta - theta_r).
        gth = c * gs - s * gc + ge1 * e2 - ge2 * qu
        gpos = np.empty_like(pos)
        np.subtract(ge1 * ca, ge2 * sa, out=gpos[:, 0])
        np.add(ge1 * sa, ge2 * ca, out=gpos[:, 1])
        # Through the closed-form KM: positions are cumulative sums of v_before (cos, sin)(th_before).
        gcum = gpos @ self.tri_inc + self.dest_grad
        gh = np.empty_like(pos)
        np.multiply(cb * gcum[:, 0] + sb * gcum[:, 1], self.dt, out=gh[:, 0])  # d/d(v increments)
        np.multiply((cb * gcum[:, 1] - sb * gcum[:, 0]) * before[:, 0], self.dt, out=gh[:, 1])
        gh[:, 1] += gth
        ginc = gh @ self.tri_strict
        ginc[:, 1] += gth
        ginc[:, 1] /= 1.0 + a1dt * a1dt  # d atan(a1 dt) / d(a1 dt)
        ginc *= self.std_dt
        ginc += z @ self.jerk_mat
        return ginc

    def _optimise_np(self, z, iterations: int, lr: float, clip: float):
        """`iterations` clipped gradient steps from z (B, 2, T); returns the new z."""
        z = z.copy()
        for _ in range(iterations):
            g = self._grad_np(z)
            if not math.isinf(clip):
                norm = np.abs(g).max(axis=(1, 2), keepdims=True)
                g *= np.minimum(clip / (norm + 1e-6), 1.0)
            z -= lr * g
        return z

    # -- public (torch) -------------------------------------------------------------------------

    def grad(self, z: torch.Tensor) -> torch.Tensor:
        """dJ/dz (B, 2, T) of the total C^km at z (B, 2, T)."""
        g = self._grad_np(z.detach().cpu().numpy().astype(self.dtype))
        return torch.from_numpy(g).to(self.tdtype)

    def optimise(self, z: torch.Tensor, iterations: int, lr: float, clip: float) -> torch.Tensor:
        """Run the planner's gradient descent from z (B, 2, T) (inf-norm clip per ego)."""
        out = self._optimise_np(z.detach().cpu().numpy().astype(self.dtype), iterations, lr, clip)
        return torch.from_numpy(out).to(self.tdtype)

    def terms(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """Raw C^km terms and the weighted total, each (B,), at z (B, 2, T)."""
        B, T = self.B, self.T
        zn = z.detach().cpu().numpy().astype(self.dtype)
        *_, pos, _, _, _, _, _, _, _, inv_ix = self._forward(zn)
        b, r = self._b, self._r
        torch.bmm(self.w_t, self.xy_t, out=b)
        torch.sub(self.dk_t, b.abs(), out=r).clamp_min_(0.0)
        m_a = (r[:, 0] * torch.minimum(r[:, 1], self.cap)).pow(self.alpha)  # (S, P)
        per_step = torch.bmm(self.values, m_a[:, :, None]) * self.term_scale  # (S, 3, 1)
        inv_ix_t = torch.from_numpy(np.ascontiguousarray(inv_ix)).to(self.tdtype)
        mask_terms = (per_step.reshape(B, T, 3) * inv_ix_t[..., None]).sum(1)
        out = {
            "proximity": mask_terms[:, 0],
            "lane": mask_terms[:, 1],
            "offroad": mask_terms[:, 2],
            "jerk": jerk_cost(z.detach().to(self.tdtype).transpose(1, 2)),
            "destination": torch.from_numpy(-(pos[:, 0, -1] - pos[:, 0, 0])).to(self.tdtype),
        }
        weights = self.cfg.weights
        out["total"] = sum(weights[key] * out[key] for key in KM_TERMS)
        return out


# ------------------------------------------------------------------------------------------------
# The planner


class DfmKmMpc:
    """Batched DFM-KM MPC: gradient descent on the action plan through the KM and C^km."""

    def __init__(self, config: DfmKmMpcConfig | None = None):
        self.config = config or DfmKmMpcConfig()

    def _stats(self, dtype, device):
        mean = torch.tensor(self.config.action_mean, dtype=dtype, device=device)
        std = torch.tensor(self.config.action_std, dtype=dtype, device=device)
        return mean, std

    def normalise(self, actions: torch.Tensor) -> torch.Tensor:
        """Physical actions (..., 2) -> z-scored."""
        mean, std = self._stats(actions.dtype, actions.device)
        return (actions - mean) / std

    def denormalise(self, z: torch.Tensor) -> torch.Tensor:
        """z-scored actions (..., 2) -> physical [m/s^2, rad/s]."""
        mean, std = self._stats(z.dtype, z.device)
        return mean + std * z

    def _check(self, ego_states, ref_states, frames, lengths, widths, prev_plan):
        cfg = self.config
        if ego_states.dim() != 2 or ego_states.shape[-1] != 5:
            raise ValueError(f"ego_states: expected (B, 5), got {tuple(ego_states.shape)}")
        B = ego_states.shape[0]
        if ref_states.shape != (B, cfg.horizon, 5):
            raise ValueError(
                f"ref_states: expected (B={B}, T={cfg.horizon}, 5), got {tuple(ref_states.shape)}"
            )
        check_frames(frames, cfg.cost.raster, (B, cfg.horizon))
        for name, t in (("lengths", lengths), ("widths", widths)):
            if t.shape != (B,):
                raise ValueError(f"{name}: expected ({B},), got {tuple(t.shape)}")
            if not bool((t > 0).all()):
                raise ValueError(f"{name}: must be > 0 [m]")
        if prev_plan is not None and prev_plan.shape != (B, cfg.horizon, 2):
            raise ValueError(
                f"prev_plan: expected (B={B}, T={cfg.horizon}, 2), got {tuple(prev_plan.shape)}"
            )
        if not bool(torch.isfinite(ego_states).all()) or not bool(torch.isfinite(ref_states).all()):
            raise ValueError("ego_states/ref_states: non-finite values")

    def initial_plan(self, ego_states: torch.Tensor, prev_plan: torch.Tensor | None = None) -> torch.Tensor:
        """Starting z (B, T, 2): physical zero action, or the shifted previous plan (warm start)."""
        cfg = self.config
        dtype, dev = ego_states.dtype, ego_states.device
        zero = self.normalise(torch.zeros(2, dtype=dtype, device=dev))
        z = zero.expand(ego_states.shape[0], cfg.horizon, 2).clone()
        if cfg.warm_start and prev_plan is not None:
            z[:, :-1] = self.normalise(prev_plan.to(dtype)[:, 1:])
        return z

    def plan(
        self,
        ego_states: torch.Tensor,
        ref_states: torch.Tensor,
        frames: torch.Tensor,
        lengths: torch.Tensor,
        widths: torch.Tensor,
        prev_plan: torch.Tensor | None = None,
    ) -> PlanResult:
        """Optimise the plans of B egos.

        ego_states (B, 5) current KM states [world frame]; ref_states (B, T, 5) the poses the frames
        are centred on (the reference trajectory of the environment prediction); frames
        (B, T, 3|4, rows, cols) float in [0, 1], frame t the environment after action t; lengths,
        widths (B,) [m]; prev_plan (B, T, 2) physical, the previous step's `PlanResult.actions`
        (used only with warm_start).  The computation runs in ego_states' dtype.
        """
        self._check(ego_states, ref_states, frames, lengths, widths, prev_plan)
        with torch.no_grad():
            z0 = self.initial_plan(ego_states, prev_plan)
            if self.config.backend == "autograd":
                z, terms = self._optimise_autograd(ego_states, ref_states, frames, lengths, widths, z0)
            else:
                z, terms = self._optimise_sparse(ego_states, ref_states, frames, lengths, widths, z0)
            actions = self.denormalise(z)
            states = kinematics.rollout(ego_states, actions, self.config.dt)
        return PlanResult(
            actions=actions, first=actions[:, 0], cost=terms["total"], terms=terms, states=states
        )

    # -- sparse backend -------------------------------------------------------------------------

    def _chunks(self, frames: torch.Tensor) -> list[slice]:
        """Consecutive groups of egos whose padded pixel lists stay near chunk_pixels."""
        img = frames[:, :, :3]
        occ = ((img[:, :, CH_LANES] > 0) | (img[:, :, CH_OFFROAD] > 0)).sum((-2, -1))
        occ = occ + (img[:, :, CH_VEHICLES] > 0).sum((-2, -1))
        per_ego = occ.amax(1).tolist()  # padded length if alone
        T = frames.shape[1]
        out, start, worst = [], 0, 0
        for b, n in enumerate(per_ego):
            worst_new = max(worst, n)
            if b > start and (b - start + 1) * T * worst_new > self.config.chunk_pixels:
                out.append(slice(start, b))
                start, worst_new = b, n
            worst = worst_new
        out.append(slice(start, len(per_ego)))
        return out

    def _optimise_sparse(self, ego_states, ref_states, frames, lengths, widths, z0):
        cfg = self.config
        mean, std = self._stats(ego_states.dtype, ego_states.device)
        zs, terms = [], []
        for sl in self._chunks(frames):
            obj = SparseKmObjective(
                ego_states[sl], ref_states[sl], frames[sl], lengths[sl], widths[sl], cfg.cost, mean, std,
                cfg.dt,
            )
            z = obj.optimise(z0[sl].transpose(1, 2), cfg.iterations, cfg.lr, cfg.grad_clip)
            z = z.clamp(-cfg.action_clip, cfg.action_clip)
            zs.append(z.transpose(1, 2))
            terms.append(obj.terms(z))
        keys = terms[0].keys()
        return torch.cat(zs), {k: torch.cat([t[k] for t in terms]) for k in keys}

    # -- autograd backend (reference) -----------------------------------------------------------

    def objective_autograd(self, z, ego_states, ref_states, frames, lengths, widths):
        """C^km terms and dJ/dz (B, T, 2) at z (B, T, 2) via kinematics.rollout, km_cost, autograd."""
        with torch.enable_grad():
            z = z.detach().requires_grad_(True)
            states = kinematics.rollout(ego_states, self.denormalise(z), self.config.dt)
            terms = km_cost(states, ref_states, frames, lengths, widths, z, self.config.cost)
            (g,) = torch.autograd.grad(terms["total"].sum(), z)
        return {k: v.detach() for k, v in terms.items()}, g

    def _optimise_autograd(self, ego_states, ref_states, frames, lengths, widths, z):
        cfg = self.config
        for _ in range(cfg.iterations):
            _, g = self.objective_autograd(z, ego_states, ref_states, frames, lengths, widths)
            z = z - cfg.lr * _clip(g, cfg.grad_clip, dims=(1, 2))
        z = z.clamp(-cfg.action_clip, cfg.action_clip)
        terms, _ = self.objective_autograd(z, ego_states, ref_states, frames, lengths, widths)
        return z, terms


def _clip(g: torch.Tensor, limit: float, dims: tuple[int, ...]) -> torch.Tensor:
    """Scale g so that its max |.| over dims is <= limit (torch's inf-norm clip_grad_norm_)."""
    if math.isinf(limit):
        return g
    norm = g.abs().amax(dim=dims, keepdim=True)
    return g * (limit / (norm + 1e-6)).clamp_max(1.0)


# ------------------------------------------------------------------------------------------------
# Benchmark


def _bench_scene(batch: int, horizon: int = 30, seed: int = 0, dtype=torch.float32):
    """A synthetic I-80-like scene: 6 lanes of 3.7 m, off-road on both sides, traffic at constant
    velocity, rendered around each ego's constant-velocity reference with anti-aliased edges.
    Returns (ego_states (B,5), ref_states (B,T,5), frames (B,T,3,117,24), lengths, widths)."""
    from ppuu.raster_spec import DEFAULT_SPEC as spec

    gen = torch.Generator().manual_seed(seed)
    lanes, lw, dt = 6, 3.7, kinematics.DT
    b = torch.arange(batch)
    lane = b % lanes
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
    """Wall time of one DFM-KM planning step (the optimisation, frames given) for `batch` egos.

    Uses the synthetic scene of `_bench_scene` and `threads` intra-op threads (restored after).
    Returns {"batch", "backend", "threads", "ms_per_step" (median over repeats), "ms_per_ego",
    "ms_min", "pixels_per_frame"}.
    """
    ego, ref, frames, lengths, widths = _bench_scene(batch)
    mpc = DfmKmMpc(DfmKmMpcConfig(backend=backend))
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        mpc.plan(ego, ref, frames, lengths, widths)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            mpc.plan(ego, ref, frames, lengths, widths)
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(old)
    img = frames[:, :, :3]
    occupied = ((img[:, :, CH_LANES] > 0) | (img[:, :, CH_OFFROAD] > 0)).sum()
    occupied = occupied + (img[:, :, CH_VEHICLES] > 0).sum()
    med = statistics.median(times) * 1e3
    return {
        "batch": batch,
        "backend": backend,
        "threads": threads,
        "ms_per_step": med,
        "ms_per_ego": med / batch,
        "ms_min": min(times) * 1e3,
        "pixels_per_frame": float(occupied) / (batch * frames.shape[1]),
    }
