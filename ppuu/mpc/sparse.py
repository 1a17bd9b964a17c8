"""C^km of a plan and its gradient at the frames' non-zero pixels (`SparseKmObjective`): the default
backend of `ppuu.mpc.planner.DfmKmMpc`.

*Speed.*  A straightforward autograd loop over 30 x 117 x 24 masks costs ~0.5 s per planning step on
one CPU thread with a step-by-step KM (reference/cpu-cost-model.md; ~0.1 s with the closed form:
`backend="autograd"`).  `SparseKmObjective` evaluates the same C^km (equal to costs.km_cost after
kinematics.rollout to ~1e-9 relative in float64, value and gradient, tested) without autograd:

- the frames do not change across iterations, so their non-zero pixels are extracted once per plan
  into padded per-step lists of "entries": offsets (f, l) [m] from the reference centre, the
  weighted channel values^p, vehicle entries (M^car, flat nose) apart from lane/off-road ones;
- per iteration the KM pose of each step becomes a 2x3 matrix W (shift, rotation and the masks'
  1/(d - l/2) scales), b = W [f, l, -1] is one batched matmul, the masks and their derivative
  w.r.t. b are a dozen elementwise passes on reused buffers, and dcost/dW is a second matmul;
- dcost/dW is chained by hand to the KM states (pose) and through the closed-form KM (cumulative
  sums are triangular matmuls) to z, in NumPy on (B, T) arrays;
- the normaliser Z factors into a speed-dependent part applied per step after the pixel sums and
  a per-ego part folded into the entry weights.

Measured on the project's shared 2-core VM, one thread, CPU time of the planning thread (the whole
`plan` call: extraction, 27 iterations, final terms): 7.8-8.3 ms for one ego in a middle lane
(~1270 non-zero pixels per frame), 10.0-10.6 ms for one ego beside the off-road area (~1830),
~9.1 ms per ego at B = 150 (mixed lanes); the autograd backend takes ~105 ms for the same ego.
One iteration costs ~80 us of fixed overhead plus ~0.1 us per (step x entry).  `ppuu.bench.mpc.bench_mpc`
measures it.  Large batches are processed `chunk_egos` at a time; egos are independent, so chunking does not
change the plan.  The sparse backend is CPU code: inputs on a GPU are moved to the CPU and the
results moved back.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from ppuu.costs import KM_TERMS, KmCostConfig, discount_weights, jerk_cost
from ppuu.raster_spec import CH_LANES, CH_OFFROAD, CH_VEHICLES, RasterSpec


class _Workspace:
    """Arrays reused across planning steps.

    Fresh multi-megabyte allocations are returned to the OS when freed and page-faulted in again on
    the next use, which costs more than the arithmetic done in them; a planner called every step
    keeps them instead.  `get` hands out views of the first prod(shape) elements of a per-name buffer
    (contents undefined).
    """

    def __init__(self):
        self._bufs: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        n = math.prod(shape)
        buf = self._bufs.get(name)
        if buf is None or buf.dtype != dtype or buf.size < n:
            buf = np.empty(max(n, int(1.25 * buf.size) if buf is not None else n), dtype=dtype)
            self._bufs[name] = buf
        return buf[:n].reshape(shape)


@functools.lru_cache(maxsize=8)
def _pixel_tables(spec: RasterSpec, dtype, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Forward and left offsets [m] of each pixel of `steps` flattened frames, (steps * rows * cols,)."""
    fwd, left = (t.numpy() for t in spec.pixel_offsets(dtype=torch.float64))
    tab_f = np.tile(np.repeat(fwd, spec.cols), steps).astype(dtype)
    tab_l = np.tile(np.tile(left, spec.rows), steps).astype(dtype)
    tab_f.setflags(write=False)
    tab_l.setflags(write=False)
    return tab_f, tab_l


_FAR = 1.0e4
"""Forward offset [m] of padding entries: outside every mask, so they contribute exactly zero."""


class SparseKmObjective:
    """C^km of a plan as a function of its z-scored actions, at the frames' non-zero pixels only.

    Built once per planning step from ego_states (B, 5), ref_states (B, T, 5), frames
    (B, T, 3|4, rows, cols) in [0, 1] and lengths, widths (B,) [m] (CPU tensors; the computation
    runs in ego_states' dtype); then `grad(z)` returns dJ/dz, `optimise(z, ...)` runs the planner's
    descent and `terms(z)` returns the raw terms and the total, for z-scored plans z (B, 2, T)
    (channel-major, so that the cumulative sums of the closed-form KM are matmuls along the last
    axis).  Equal to kinematics.rollout followed by costs.km_cost (tested in float64).

    Per step s = (ego, t) the pixels are "entries" e of a padded list of length P: its non-zero
    vehicle pixels (mask M^car, lateral factor capped at 1) left-aligned, its lane/off-road pixels
    (M^side) right-aligned, padding (far outside every mask) between.  With the scaled pose matrix
    W_s (2, 3) = [[kx c, kx s, kx e1], [-ky s, ky c, ky e2]] and [f, l, -1] the entry's offsets [m]
    from the reference centre,

        b = W_s [f, l, -1]^T = (kx B_1, ky B_2),   r = (d_x kx - |b_1|, d_y ky - |b_2|)^+,
        m = r_x r_y (r_y capped at 1 for vehicle entries),   cost_s = sum_e v_e m^alpha / I_x(s)

    (kx = 1/(d_x - l/2), ky = 1/(d_y - w/2), v_e the entry's weighted channel values^p), so
    dcost_s/dW_s = -(1/I_x) sum_e sign(b) (dcost/dr) [f, l, -1] is a second batched matmul.  The
    pixel-sized work runs in torch on reused buffers; the per-step chain (a few numbers per step
    and ego) runs in NumPy, whose per-call overhead is ~3x lower.  With a shared `workspace` (the
    planner's), building another objective invalidates this one.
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
        workspace: _Workspace | None = None,
    ):
        tdtype = ego_states.dtype
        dtype = np.float64 if tdtype == torch.float64 else np.float32
        B, T = ref_states.shape[:2]
        self.cfg, self.B, self.T, self.dt = cost, B, T, dt
        self.tdtype, self.dtype = tdtype, dtype
        self.alpha = float(cost.alpha)
        self.ws = workspace or _Workspace()
        # Half-width of the dead zone of sign(b) (b is dimensionless: ~0.02-0.3 per metre).
        self.sign_eps = 1e-9 if dtype == np.float64 else 1e-4

        def arr(t):
            return t.detach().cpu().to(torch.float64).numpy()

        ego = arr(ego_states)
        lengths_np, widths_np = arr(lengths).reshape(B), arr(widths).reshape(B)
        std = arr(action_std).reshape(1, 2, 1)
        self.std_dt = (std * dt).astype(dtype)
        self.mean_dt = (arr(action_mean).reshape(1, 2, 1) * dt).astype(dtype)
        self.half_l = (lengths_np / 2)[:, None].astype(dtype)  # (B, 1)
        self.len_b = lengths_np[:, None].astype(dtype)
        # Positions are kept relative to the ego's start (float32 precision at x ~ 500 m).
        theta0 = np.arctan2(ego[:, 3], ego[:, 2])
        self.base = np.stack([ego[:, 4], theta0], axis=1)[:, :, None].astype(dtype)  # (B, 2, 1)
        ref = arr(ref_states)
        ur = ref[..., 2:4] / np.linalg.norm(ref[..., 2:4], axis=-1, keepdims=True)
        self.theta_r = np.arctan2(ur[..., 1], ur[..., 0]).astype(dtype)  # (B, T)
        cr = ref[..., 0:2] + lengths_np[:, None, None] / 2 * ur - ego[:, None, 0:2]
        self.cdtype = np.complex128 if dtype == np.float64 else np.complex64
        self.ur_conj = np.exp(-1j * self.theta_r).astype(self.cdtype)  # (B, T)
        self.cr = (cr[..., 0] + 1j * cr[..., 1]).astype(self.cdtype)  # (B, T) reference centres
        # x @ tri_up = cumsum along the last axis; g @ tri_inc = reverse inclusive cumsum,
        # g @ tri_strict = reverse exclusive cumsum.
        ones = np.ones((T, T), dtype=dtype)
        self.tri_up_dt = np.triu(ones) * dtype(dt)
        self.tri_inc = np.tril(ones)
        self.tri_strict = np.tril(ones, -1)
        diff = np.eye(T, dtype=dtype)[1:] - np.eye(T, dtype=dtype)[:-1]
        self.jerk_mat = (2.0 * cost.jerk_weight / T) * (diff.T @ diff)  # d(w_j C_jerk)/dz = z @ this
        dest = np.full(T, -cost.destination_weight)  # d(-w_d x_{T-1})/dx_k, reverse-cumsummed
        dest[0] += cost.destination_weight  # d(+w_d x_0)/dx_0
        self.dest_grad = dest.astype(self.cdtype)  # (x + iy) components
        # Lateral mask constants per ego (d_y does not depend on the speed).
        dy = widths_np / 2 + cost.lane_width
        ky = 1.0 / (dy - widths_np / 2)
        self.ky, self.neg_ky = ky[:, None].astype(dtype), -ky[:, None].astype(dtype)
        # Pose matrices and d k, shared with torch (the pixel-sized work) without copies.
        self.w_np = np.zeros((B, T, 2, 3), dtype=dtype)
        self.dk_np = np.zeros((B, T, 2, 1), dtype=dtype)
        self.dk_np[:, :, 1, 0] = (dy * ky)[:, None]
        self.h_np = np.zeros((B, T, 2, 3), dtype=dtype)
        self._w_views = [self.w_np[:, :, i, j] for i in range(2) for j in range(3)]
        self._h_views = [self.h_np[:, :, i, j] for i in range(2) for j in range(3)]
        self._dxkx = self.dk_np[:, :, 0, 0]
        self.dx_offset = (cost.safe_time * lengths_np[:, None] + cost.safe_margin).astype(dtype)
        self._ub = np.empty((B, T), dtype=self.cdtype)  # heading before each step; the first is u0
        self._ub[:, 0] = np.exp(1j * theta0)
        self._vb = np.empty((B, T), dtype=dtype)
        self._vb[:, 0] = ego[:, 4]
        self.w_t = torch.from_numpy(self.w_np).view(B * T, 2, 3)
        self.dk_t = torch.from_numpy(self.dk_np).view(B * T, 2, 1)
        self.h_t = torch.from_numpy(self.h_np).view(B * T, 2, 3)
        a = self.alpha
        self.ix_const = (a + 1) / 2 / self.sign_eps  # 1/I_x = ix_const eps / (d_x (d_x kx)^alpha)
        disc = discount_weights(T, cost.gamma, dtype=torch.float64).numpy()  # (T,)
        if cost.normalise:
            iy_side = 2 * dy ** (a + 1) / ((a + 1) * (dy - widths_np / 2) ** a)
            iy_car = 2 * (widths_np / 2 + (dy - widths_np / 2) / (a + 1))
            group = np.stack([iy_car, iy_side], axis=1) / cost.raster.pixel**2  # (B, 2)
        else:
            group = np.ones((B, 2))
        # (S, 2): k gamma^(t+1) / T / (I_y / pixel^2) for vehicle and side entries; the
        # speed-dependent 1/I_x is applied per step after the pixel sums.
        self.term_scale = (cost.mask_scale * disc[None, :, None] / group[:, None, :]).reshape(B * T, 2)
        self._extract(frames)

    def _extract(self, frames):
        """Non-zero pixels of each frame into padded per-step entry lists.

        Row s of the (S, P) lists holds step s's vehicle entries left-aligned and its lane/off-road
        entries right-aligned, P = max_s(vehicles + side), so that only the columns where both
        kinds can occur need a per-entry flat-nose cap.
        """
        spec, cfg, ws, dtype = self.cfg.raster, self.cfg, self.ws, self.dtype
        S, RC = self.B * self.T, spec.rows * spec.cols
        img = frames.detach().cpu().reshape(S, frames.shape[2], RC)
        img = img.numpy() if img.dtype == self.tdtype else img.to(self.tdtype).numpy()
        lanes, veh, off = img[:, CH_LANES], img[:, CH_VEHICLES], img[:, CH_OFFROAD]
        car = ws.get("occ_car", (S, RC), np.bool_)
        side = ws.get("occ_side", (S, RC), np.bool_)
        np.greater(veh, 0.0, out=car)
        np.greater(lanes, 0.0, out=side)
        side |= off > 0.0
        n_car, n_side = np.count_nonzero(car, axis=1), np.count_nonzero(side, axis=1)
        P = max(int((n_car + n_side).max()), 1)
        tab_f, tab_l = _pixel_tables(spec, dtype, S)
        xy = ws.get("xy", (S, 3, P), dtype)
        xy[:, 0] = _FAR
        xy[:, 1] = 0.0
        xy[:, 2] = -1.0
        gw = ws.get("gw", (S, P), dtype)  # alpha * the total's weight of m^alpha
        values = ws.get("values", (S, 3, P), dtype)  # (vehicles, lanes, off-road)^p
        gw.fill(0.0)
        values.fill(0.0)
        slots = ws.get("slots", (S, P), np.bool_)
        a, p = self.alpha, cfg.image_power
        cols = np.arange(P)
        for occ, counts, chans, scale in (
            (car, n_car, ((0, veh, cfg.proximity_weight),), self.term_scale[:, 0]),
            (
                side,
                n_side,
                ((1, lanes, cfg.lane_weight), (2, off, cfg.offroad_weight)),
                self.term_scale[:, 1],
            ),  # noqa: E501
        ):
            flat = np.flatnonzero(occ)  # s * RC + pixel, sorted
            # Boolean assignment fills in row-major order, which is the order of `flat`.
            if occ is car:
                np.less(cols, counts[:, None], out=slots)
            else:
                np.greater_equal(cols, (P - counts)[:, None], out=slots)
            xy[:, 0][slots] = tab_f[flat]
            xy[:, 1][slots] = tab_l[flat]
            g = None
            for k, chan, weight in chans:
                v = np.ascontiguousarray(chan).reshape(-1)[flat]
                v = v * v if p == 2.0 else v**p
                values[:, k][slots] = v
                g = v * (a * weight) if g is None else g + v * (a * weight)
            g *= np.repeat(scale.astype(dtype), counts)
            gw[slots] = g
        # Columns [0, cap_all) hold only vehicles (or padding), [cap_all, cap_end) both kinds.
        cap_end = int(n_car.max())
        cap_all = min(cap_end, int((P - n_side).min()))
        self.cap_all, self.cap_end = cap_all, cap_end
        cap = ws.get("cap", (S, cap_end - cap_all), dtype)
        np.less(cols[cap_all:cap_end], n_car[:, None], out=slots[:, : cap_end - cap_all])
        np.copyto(cap, np.where(slots[:, : cap_end - cap_all], 1.0, np.inf))
        self.padded, self.pixels = P, int(n_car.sum() + n_side.sum())
        self.xy_t = torch.from_numpy(xy)
        self.gw_t = torch.from_numpy(gw)
        self.values_t = torch.from_numpy(values)
        self.cap_t = torch.from_numpy(cap)
        self._b = torch.from_numpy(ws.get("b", (S, 2, P), dtype))
        self._r = torch.from_numpy(ws.get("r", (S, 2, P), dtype))
        self._m = torch.from_numpy(ws.get("m", (S, P), dtype))
        self._t = torch.from_numpy(ws.get("t", (S, P), dtype))
        self._open = torch.from_numpy(ws.get("open", (S, cap_end), dtype))
        # Views used every iteration, made once (a view costs about a microsecond).
        r, b = self._r, self._b
        self._rx, self._ry, self._b0, self._b1 = r[:, 0], r[:, 1], b[:, 0], b[:, 1]
        self._ry_all, self._open_all = r[:, 1, :cap_all], self._open[:, :cap_all]
        self._ry_mix, self._open_mix = r[:, 1, cap_all:cap_end], self._open[:, cap_all:cap_end]
        self._ry_cap = r[:, 1, :cap_end]
        self._xy_tt = self.xy_t.transpose(1, 2)

    # -- the per-step chain (NumPy) -------------------------------------------------------------

    def _forward(self, z):
        """KM rollout and pose matrices for z (B, 2, T); fills w_np, dk_np; returns the cache.

        Planar vectors are complex numbers here (x + iy): a heading is exp(i theta), and rotating
        into a heading's frame is a product with its conjugate.
        """
        inc = z * self.std_dt + self.mean_dt  # (B, 2, T): a0 dt, a1 dt
        a1dt = inc[:, 1].copy()
        np.arctan(a1dt, out=inc[:, 1])  # heading increments atan(a1 dt)
        after = np.add.accumulate(inc, axis=2)
        after += self.base  # (v, theta) after each step
        ua = np.exp(1j * after[:, 1]).astype(self.cdtype, copy=False)  # KM heading after each step
        ub, vb = self._ub, self._vb  # heading and speed before each step: the previous "after"
        ub[:, 1:] = ua[:, :-1]
        vb[:, 1:] = after[:, 0, :-1]
        pos = (ub * vb) @ self.tri_up_dt  # positions after each step, rel. to the start
        rel = ua * self.ur_conj  # (c, s): the KM heading in the reference frame
        qe = (pos - self.cr) * np.conj(ua)  # (q.u, q.n): rear-centre - reference centre, KM frame
        c, s, qu, e2 = rel.real, rel.imag, qe.real, qe.imag
        dx = np.maximum(after[:, 0], self.cfg.min_speed)
        dx *= self.cfg.safe_time
        dx += self.dx_offset  # d_x = 1.5 (max(10, v) + l) + 1
        kx = 1.0 / (dx - self.half_l)
        w00, w01, w02, w10, w11, w12 = self._w_views
        np.multiply(kx, c, out=w00)
        np.multiply(kx, s, out=w01)
        np.multiply(kx, qu + self.half_l, out=w02)  # kx e1
        np.multiply(self.neg_ky, s, out=w10)
        np.multiply(self.ky, c, out=w11)
        np.multiply(self.ky, e2, out=w12)
        dxkx = self._dxkx
        np.multiply(dx, kx, out=dxkx)
        if self.cfg.normalise:
            inv_ix = self.ix_const / (dx * dxkx**self.alpha)  # 1 / (eps I_x)
        else:
            inv_ix = np.full_like(dx, 1.0 / self.sign_eps)  # 1 / eps
        return a1dt, ub, vb, pos, ua, qu, e2, c, s, kx, inv_ix

    def _masks(self):
        """b = W [f, l, -1] and r = (d k - |b|)^+ with the vehicle entries' r_y capped at 1."""
        b, r = self._b, self._r
        torch.bmm(self.w_t, self.xy_t, out=b)
        torch.abs(b, out=r)
        torch.sub(self.dk_t, r, out=r).clamp_min_(0.0)
        # open = 1 off the flat nose, where r_y has a slope.
        if self.cap_all:
            torch.lt(self._ry_all, 1.0, out=self._open_all)
            self._ry_all.clamp_max_(1.0)
        if self.cap_end > self.cap_all:
            torch.lt(self._ry_mix, self.cap_t, out=self._open_mix)
            torch.minimum(self._ry_mix, self.cap_t, out=self._ry_mix)
        return b, r

    def _pixels_grad(self):
        """-(I_x / eps) dcost/dW into h_np, from the pose matrices in w_np, dk_np."""
        b, _ = self._masks()
        m, t, rx, ry = self._m, self._t, self._rx, self._ry
        torch.mul(rx, ry, out=m)
        if self.alpha == 1.0:
            torch.gt(m, 0.0, out=m)  # m^0, taken as 0 outside the mask
        elif self.alpha != 2.0:
            m.pow_(self.alpha - 1.0)
        m.mul_(self.gw_t)  # d cost / d m
        torch.mul(m, ry, out=t)  # d cost / d r_x
        torch.mul(m, rx, out=ry)  # d cost / d r_y (r_y is no longer needed)
        if self.cap_end:
            self._ry_cap.mul_(self._open)
        # sign(b) dcost/dr = -dcost/db.  |b| has a kink at 0, which the centre row (f = 0) sits on
        # whenever the KM pose equals the reference, e.g. at the first iteration; like autograd's
        # sign(0) = 0 we take the symmetric subgradient there, for |b| within a few rounding errors
        # (the ramp clamp(b, -eps, eps); the 1/eps is applied to h).
        b.clamp_(-self.sign_eps, self.sign_eps)
        torch.mul(t, self._b0, out=self._b0)
        torch.mul(ry, self._b1, out=self._b1)
        torch.bmm(b, self._xy_tt, out=self.h_t)

    def _grad_np(self, z):
        """dJ/dz (B, 2, T) at z (B, 2, T), NumPy."""
        a1dt, ub, vb, pos, ua, qu, e2, c, s, kx, inv_ix = self._forward(z)
        self._pixels_grad()
        # h = -eps I_x dcost/dW, W = [[kx c, kx s, kx e1], [-ky s, ky c, ky e2]].
        h00, h01, h02, h10, h11, h12 = self._h_views
        fx, fy = kx * inv_ix, self.ky * inv_ix
        minus_gc = h00 * fx + h11 * fy
        gs = h10 * fy - h01 * fx
        minus_ge = np.empty_like(ua)  # -(dcost/de1 + i dcost/de2)
        np.multiply(h02, fx, out=minus_ge.real)
        np.multiply(h12, fy, out=minus_ge.imag)
        # To the KM state: e1 = q.u + l/2, e2 = q.n, (c, s) = (cos, sin)(theta - theta_r), so
        # dcost/dtheta = c gs - s gc + ge1 e2 - ge2 (q.u) and dcost/dq = (ge1 + i ge2) u.
        gth = c * gs + s * minus_gc + (minus_ge.imag * qu - minus_ge.real * e2)
        # Through the closed-form KM: positions are cumulative sums of v_before u_before dt.
        gcum = self.dest_grad - (minus_ge * ua) @ self.tri_inc  # dcost/d(velocity increments)
        gw = gcum * np.conj(ub)  # (d/dv_before, v_before d/dtheta_before) / dt
        gh = np.empty_like(z)
        np.multiply(gw.real, self.dt, out=gh[:, 0])
        np.multiply(gw.imag, vb * self.dt, out=gh[:, 1])
        gh[:, 1] += gth
        ginc = gh @ self.tri_strict
        ginc[:, 1] += gth
        ginc[:, 1] /= 1.0 + a1dt * a1dt  # d atan(a1 dt) / d(a1 dt)
        ginc *= self.std_dt
        ginc += z @ self.jerk_mat
        return ginc

    def _optimise_np(self, z, iterations: int, lr: float, clip: float):
        z = z.copy()
        for _ in range(iterations):
            g = self._grad_np(z)
            if not math.isinf(clip):
                norm = np.abs(g).max(axis=(1, 2), keepdims=True)
                g *= np.minimum(clip / (norm + 1e-6), 1.0)
            z -= lr * g
        return z

    def _np(self, z: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(z.detach().cpu().numpy(), dtype=self.dtype)

    # -- public (torch) -------------------------------------------------------------------------

    def grad(self, z: torch.Tensor) -> torch.Tensor:
        """dJ/dz (B, 2, T) of the total C^km at z (B, 2, T)."""
        return torch.from_numpy(self._grad_np(self._np(z)))

    def optimise(self, z: torch.Tensor, iterations: int, lr: float, clip: float) -> torch.Tensor:
        """The planner's descent from z (B, 2, T): z <- z - lr g with g clipped per ego to
        max |g| <= clip (torch's inf-norm clip_grad_norm_: g * min(1, clip / (max|g| + 1e-6)))."""
        return torch.from_numpy(self._optimise_np(self._np(z), iterations, lr, clip))

    def terms(self, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """Raw C^km terms and the weighted total, each (B,), at z (B, 2, T)."""
        B, T = self.B, self.T
        zn = self._np(z)
        *_, pos, _, _, _, _, _, _, inv_ix = self._forward(zn)
        scale = torch.from_numpy(self.term_scale * (self.sign_eps * inv_ix).reshape(-1, 1))  # (S, 2)
        _, r = self._masks()
        m_a = (r[:, 0] * r[:, 1]).pow_(self.alpha)[:, :, None]  # (S, P, 1)
        sums = torch.bmm(self.values_t, m_a)[..., 0]  # (S, 3)
        prox = sums[:, 0] * scale[:, 0]
        lane, offroad = sums[:, 1] * scale[:, 1], sums[:, 2] * scale[:, 1]
        mask_terms = torch.stack([prox, lane, offroad], dim=1).reshape(B, T, 3).sum(1)
        out = {
            "proximity": mask_terms[:, 0],
            "lane": mask_terms[:, 1],
            "offroad": mask_terms[:, 2],
            "jerk": jerk_cost(torch.from_numpy(zn).transpose(1, 2)),
            "destination": torch.from_numpy(-(pos[:, -1].real - pos[:, 0].real)),
        }
        weights = self.cfg.weights
        out["total"] = sum(weights[key] * out[key] for key in KM_TERMS)
        return {k: v.to(self.tdtype) for k, v in out.items()}
