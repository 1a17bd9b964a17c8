"""Costs of the ego's situation in its rasters: the PPUU cost episodes log, and the paper's C^km.

Both read ego-centred rasters (DESIGN.md §4; `ppuu.raster_spec`): frames (..., 3, 117, 24) float in
[0, 1], channel 0 lane markings, 1 other vehicles, 2 off-road (a 4th ego channel, if present, is
ignored).  Everything is in metres, seconds and m/s; pixel centres come from `RasterSpec.pixel_offsets`
(forward offset f_i [m, + ahead], left offset l_j [m, + left], 0.617 m pixels).

**PPUU cost** (`ppuu_cost`; Henaff et al. 2019, reference digest §4), the per-step cost episodes log.
The ego sits at the raster centre, aligned.  With L, W the ego's length and width [m], v its speed:

    proximity = max_ij  P_x(f_i) P_y(l_j) G_ij
        P_x(f) = clamp(1 - (|f| - h_x) / (1.5 s * |v| + 1 m), 0, 1),   h_x = max(L - 1 m, 0) / 2
        P_y(l) = clamp((W - |l|) / (W - h_y), 0, 1),                    h_y = max(W - 1 m, 0) / 2
    lane      = max_ij  Q_x(f_i) Q_y(l_j) R_ij,   offroad = max_ij Q_x(f_i) Q_y(l_j) O_ij
        Q_x(f) = 1[|f| <= L/2]  (the footprint rows),   Q_y(l) = clamp(1 - |l| / (3.7 m / 2), 0, 1)

P is 1 over the footprint less PPUU's 1 m of tolerated overlap and falls linearly to 0 at the safe
distance 1.5 s * v + 1 m ahead and behind, and at one car width W from the centre line sideways;
Q is the footprint rows times a ramp that is 1 on the centre line and 0 half a lane away, so the lane
cost peaks when the ego straddles a marking.

**C^km** (`km_cost`; the paper's appendix "DFM-KM MPC cost"), differentiable w.r.t. the ego states.
Frame t is rendered around a *reference* pose r_t (centre c_r = rear-centre + l/2 u_r, heading u_r,
left normal n_r = (-u_r,y, u_r,x)); the KM state s_t (centre c_s, heading u_s, normal n_s) places the
masks.  The world position of pixel (i, j) is P_ij = c_r + f_i u_r + l_j n_r, and in the frame of s_t

    B_ij,1 = (P_ij - c_s) . u_s = c f_i + s l_j - e1,     c = u_r . u_s,   s = n_r . u_s
    B_ij,2 = (P_ij - c_s) . n_s = -s f_i + c l_j - e2,    e1 = (c_s - c_r) . u_s,  e2 = (c_s - c_r) . n_s

(the grid shifted by the centre offset and rotated by the heading difference; r_t is DETACHED, so the
cost is differentiable in s_t even where s_t = r_t).  With d_x = 1.5 (max(10, v) + l) + 1 (v detached)
and d_y = w/2 + 3.7 [m]:

    m_x = ((d_x - |B_1|) / (d_x - l/2))^+,   m_y = ((d_y - |B_2|) / (d_y - w/2))^+
    M^car  = (m_x min(m_y, 1))^alpha,        M^side = (m_x m_y)^alpha

Both are 0 beyond d_x ahead/behind and d_y sideways; m_x = 1 at the front and rear edges, m_y = 1 at
the sides; M^car has a flat nose (1 along the whole front and rear edges).  alpha = 2 (the reference
implementation's mask power).  Per step:

    C_prox,t = k <G_t^p, M^car_t> / Z^car_t,   C_lane,t = k <R_t^p, M^side_t> / Z^side_t,
    C_off,t  = k <O_t^p, M^side_t> / Z^side_t

and each term is gamma^(t+1)-discounted and averaged over the T steps (state index t = 0..T-1 is the
state after action t, i.e. time t+1).

*Normalisation (our choice).*  The paper writes a bare dot product; the reference implementation
divides by the mask's pixel sum, squares the image and scales by 10.  We take Z = the mask's area in
pixels, integrated in closed form over the plane,

    Z^side = I_x I_y^side / pixel^2,   Z^car = I_x I_y^car / pixel^2,
    I_x = 2 d_x^(alpha+1) / ((alpha+1) (d_x - l/2)^alpha),
    I_y^side = 2 d_y^(alpha+1) / ((alpha+1) (d_y - w/2)^alpha),   I_y^car = 2 (w/2 + (d_y - w/2) / (alpha+1)),

with k = 10 and p = 2 (the reference's factor and image power).  Why:
(1) each term is then a mask-weighted obstacle density of order 0..1 (a 4.5 m x 1.8 m car touching
the nose at 25 m/s gives C_prox,t ~ 0.34, an ego centred between two 1-px lane lines C_lane,t ~ 1.8,
an ego fully off-road C_off,t ~ 10), so 91.2 / 2.88 / 3.06 put proximity an order of magnitude above
the road terms while jerk (0.1 * O(0.1-1)) and destination (0.001 * ~75 m) stay tie-breakers, and
the gradients w.r.t. the z-scored actions are O(0.1-10), around the planner's inf-norm clip at 1.
Measured with the planner (ppuu.mpc, paper hyper-parameters): with a stopped car 28 m ahead at
10 m/s, k = 10 brakes at the -3 std bound and keeps a 7 m gap; k = 1 brakes at -0.5 m/s^2 and runs
into it within the plan; the bare dot product (~400x larger) clips every step to a sign step, so a
lane line rendered one column off-centre makes the plan brake and drift 0.6 m sideways on an empty
road, where k = 10 keeps speed and lane.  (2) Unlike the reference's pixel sum, Z does not depend on
the pose (only on the detached speed and the sizes): it adds no spurious gradient as the mask slides
out of the raster, and the planner can evaluate the cost at the non-zero pixels only.
`normalise=False, mask_scale=1` gives the paper's literal dot product.

Extra terms, on the plan (B, T, 2) in the units the jerk is measured in (the planner passes z-scored
actions) and on the states:

    C_jerk = (1/T) sum_{t=1}^{T-1} |a_t - a_{t-1}|^2,     C_dest = -(x_{T-1} - x_0)  [m]

(C_dest: metres gained along world x, which runs along the highway, between the first and the last
planned state; x_0 does not depend on the actions, so this is -x_T up to a constant.)

    C^km = 91.2 C_prox + 2.88 C_off + 3.06 C_lane + 0.1 C_jerk + 0.001 C_dest   (the paper's weights)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ppuu.bounds import bounded
from ppuu.raster_spec import CH_LANES, CH_OFFROAD, CH_VEHICLES, DEFAULT_SPEC, LANE_WIDTH, RasterSpec

PPUU_SAFE_TIME = 1.5
"""PPUU's safe time headway [s]: safe distance = 1.5 s * v + 1 m."""

PPUU_SAFE_MARGIN = 1.0
"""PPUU's safe distance at standstill [m]."""

PPUU_OVERLAP = 1.0
"""Overlap PPUU tolerates before the proximity mask reaches 1 [m] (its `alpha`)."""

KM_TERMS = ("proximity", "lane", "offroad", "jerk", "destination")
"""Names of the C^km terms, in the order `km_cost` reports them (plus "total")."""


@dataclass(frozen=True)
class KmCostConfig:
    """Weights and shape of the paper's differentiable cost C^km (defaults: DFM-KM MPC, appendix)."""

    proximity_weight: float = bounded(91.2, 0.0)
    """Weight of C_proximity (vehicles channel under M^car); the weights are >= 0."""
    offroad_weight: float = bounded(2.88, 0.0)
    """Weight of C_offroad (off-road channel under M^side)."""
    lane_weight: float = bounded(3.06, 0.0)
    """Weight of C_lane (lane-marking channel under M^side)."""
    jerk_weight: float = bounded(0.1, 0.0)
    """Weight of C_jerk, (1/T) sum |a_t - a_{t-1}|^2 on the actions given (z-scored in the planner)."""
    destination_weight: float = bounded(0.001, 0.0)
    """Weight of C_destination = -(x_{T-1} - x_0) [m]."""
    alpha: float = bounded(2.0, 1.0, 100.0)
    """Mask exponent (>= 1); higher values make the cost grow faster as objects come closer."""
    gamma: float = bounded(0.99, 0.0, 1.0, lo_open=True)
    """Per-step discount of the mask terms: step t (0-based) is weighted gamma^(t+1)."""
    safe_time: float = bounded(1.5, 0.0, 10.0, lo_open=True)
    """d_x = safe_time * (max(min_speed, v) + l) + safe_margin [s]."""
    min_speed: float = bounded(10.0, 0.0, 60.0, lo_open=True)
    """Speed floor in d_x [m/s]."""
    safe_margin: float = bounded(1.0, 0.0, 50.0, lo_open=True)
    """Constant part of d_x [m]."""
    lane_width: float = bounded(LANE_WIDTH, 0.0, 10.0, lo_open=True)
    """d_y = w/2 + lane_width [m]."""
    image_power: float = bounded(2.0, 0.0, 10.0, lo_open=True)
    """The channels enter as I^p (the reference squares them to suppress blur of predicted frames)."""
    normalise: bool = True
    """Divide each mask term by the mask's area in pixels (closed form, pose-independent)."""
    mask_scale: float = bounded(10.0, 0.0, 1000.0)
    """Factor k on the mask terms (the reference's 10)."""
    raster: RasterSpec = field(default_factory=lambda: DEFAULT_SPEC)
    """Geometry of the frames."""

    def __post_init__(self):
        if not self.alpha >= 1.0:
            raise ValueError(f"KmCostConfig.alpha must be >= 1, got {self.alpha}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"KmCostConfig.gamma must be in (0, 1], got {self.gamma}")
        for name in ("safe_time", "min_speed", "safe_margin", "lane_width", "image_power"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"KmCostConfig.{name} must be > 0, got {getattr(self, name)}")

    @property
    def weights(self) -> dict[str, float]:
        """Weight of each term, keyed as in `KM_TERMS`."""
        return {
            "proximity": self.proximity_weight,
            "lane": self.lane_weight,
            "offroad": self.offroad_weight,
            "jerk": self.jerk_weight,
            "destination": self.destination_weight,
        }


# ------------------------------------------------------------------------------------------------
# Input checks


def check_frames(frames: torch.Tensor, spec: RasterSpec, lead: tuple[int, ...] | None = None):
    if frames.dim() < 3 or frames.shape[-3] < 3 or frames.shape[-2:] != (spec.rows, spec.cols):
        raise ValueError(
            f"frames: expected shape (..., 3|4, {spec.rows}, {spec.cols}), got {tuple(frames.shape)}"
        )
    if lead is not None and tuple(frames.shape[:-3]) != lead:
        raise ValueError(f"frames: leading shape {tuple(frames.shape[:-3])} != states' {lead}")
    if frames.dtype == torch.uint8:
        raise ValueError("frames: expected float in [0, 1], got uint8 (divide by 255 first)")


def _check_last(t: torch.Tensor, n: int, name: str):
    if t.shape[-1] != n:
        raise ValueError(f"{name}: expected last dimension {n}, got shape {tuple(t.shape)}")


# ------------------------------------------------------------------------------------------------
# PPUU cost


def ppuu_cost(
    frames: torch.Tensor,
    lengths: torch.Tensor,
    widths: torch.Tensor,
    speeds: torch.Tensor,
    spec: RasterSpec = DEFAULT_SPEC,
) -> dict[str, torch.Tensor]:
    """PPUU's max-of-masked-channel costs of the ego at the raster centre (module docstring).

    frames (..., 3|4, rows, cols) float in [0, 1]; lengths, widths [m] and speeds [m/s] broadcastable
    to frames.shape[:-3].  Returns {"proximity", "lane", "offroad"}, each of shape frames.shape[:-3],
    in [0, 1]: proximity ~ 1 when another vehicle touches the ego at speed, 0 when none is within the
    safe distance.
    """
    check_frames(frames, spec)
    lead = frames.shape[:-3]
    dtype = frames.dtype if frames.is_floating_point() else torch.float32
    frames = frames.to(dtype)
    fwd, left = spec.pixel_offsets(dtype=dtype, device=frames.device)
    L = torch.as_tensor(lengths, dtype=dtype, device=frames.device).expand(lead)[..., None]
    W = torch.as_tensor(widths, dtype=dtype, device=frames.device).expand(lead)[..., None]
    v = torch.as_tensor(speeds, dtype=dtype, device=frames.device).expand(lead)[..., None]

    # Proximity: separable linear ramps (..., rows) x (..., cols).
    hx = (L - PPUU_OVERLAP).clamp_min(0.0) / 2
    safe = PPUU_SAFE_TIME * v.abs() + PPUU_SAFE_MARGIN
    px = (1 - (fwd.abs() - hx) / safe).clamp(0.0, 1.0)
    hy = (W - PPUU_OVERLAP).clamp_min(0.0) / 2
    py = ((W - left.abs()) / (W - hy)).clamp(0.0, 1.0)
    prox_mask = px[..., :, None] * py[..., None, :]
    proximity = (prox_mask * frames[..., CH_VEHICLES, :, :]).amax(dim=(-2, -1))

    # Lane / off-road: the footprint rows times a ramp peaking on the centre line.
    qx = (fwd.abs() <= L / 2).to(dtype)
    qy = (1 - left.abs() / (LANE_WIDTH / 2)).clamp_min(0.0)
    lane_mask = qx[..., :, None] * qy.expand(qx.shape[:-1] + qy.shape)[..., None, :]
    lane = (lane_mask * frames[..., CH_LANES, :, :]).amax(dim=(-2, -1))
    offroad = (lane_mask * frames[..., CH_OFFROAD, :, :]).amax(dim=(-2, -1))
    return {"proximity": proximity, "lane": lane, "offroad": offroad}


# ------------------------------------------------------------------------------------------------
# C^km: masks


def safety_extents(
    speeds: torch.Tensor, lengths: torch.Tensor, widths: torch.Tensor, config: KmCostConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """d_x = safe_time (max(min_speed, v) + l) + margin and d_y = w/2 + lane_width [m].

    The speed is detached: the masks' reach is not something the planner may shrink by braking
    in the cost's eyes (the paper's choice; gradients reach the speed through the positions).
    """
    dx = config.safe_time * (speeds.detach().clamp_min(config.min_speed) + lengths) + config.safe_margin
    dy = widths / 2 + config.lane_width
    return dx, dy


def mask_values(
    b_forward: torch.Tensor,
    b_left: torch.Tensor,
    dx: torch.Tensor,
    dy: torch.Tensor,
    lengths: torch.Tensor,
    widths: torch.Tensor,
    alpha: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """M^car and M^side at ego-frame offsets (B_1, B_2) [m] from the ego centre (broadcast).

    m_x = ((d_x - |B_1|)/(d_x - l/2))^+,  m_y = ((d_y - |B_2|)/(d_y - w/2))^+,
    M^car = (m_x min(m_y, 1))^alpha,  M^side = (m_x m_y)^alpha.
    """
    mx = ((dx - b_forward.abs()) / (dx - lengths / 2)).clamp_min(0.0)
    my = ((dy - b_left.abs()) / (dy - widths / 2)).clamp_min(0.0)
    car = (mx * my.clamp_max(1.0)).pow(alpha)
    side = (mx * my).pow(alpha)
    return car, side


def mask_areas(
    speeds: torch.Tensor, lengths: torch.Tensor, widths: torch.Tensor, config: KmCostConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Areas of M^car and M^side over the plane, in pixels (Z^car, Z^side of the module docstring).

    Shapes broadcast from the inputs; independent of the pose, so a pure normaliser.
    """
    a = config.alpha
    dx, dy = safety_extents(speeds, lengths, widths, config)
    ix = 2 * dx.pow(a + 1) / ((a + 1) * (dx - lengths / 2).pow(a))
    iy_side = 2 * dy.pow(a + 1) / ((a + 1) * (dy - widths / 2).pow(a))
    iy_car = 2 * (widths / 2 + (dy - widths / 2) / (a + 1))
    px2 = config.raster.pixel**2
    return ix * iy_car / px2, ix * iy_side / px2


def pose_in_reference(
    states: torch.Tensor, ref_states: torch.Tensor, lengths: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(c, s, e1, e2) of the module docstring: the KM pose relative to the (detached) reference.

    states, ref_states (..., 5), lengths broadcastable to (...) [m] -> four tensors (...).
    """
    ref = ref_states.detach()
    ur = ref[..., 2:4]
    cr = ref[..., 0:2] + lengths[..., None] / 2 * ur
    us = states[..., 2:4]
    cs = states[..., 0:2] + lengths[..., None] / 2 * us
    c = (ur * us).sum(-1)
    s = ur[..., 0] * us[..., 1] - ur[..., 1] * us[..., 0]
    d = cs - cr
    e1 = (d * us).sum(-1)
    e2 = -d[..., 0] * us[..., 1] + d[..., 1] * us[..., 0]
    return c, s, e1, e2


def km_masks(
    states: torch.Tensor,
    ref_states: torch.Tensor,
    lengths: torch.Tensor,
    widths: torch.Tensor,
    config: KmCostConfig = KmCostConfig(),
) -> tuple[torch.Tensor, torch.Tensor]:
    """M^car and M^side on the pixel grid of frames rendered around ref_states, placed by states.

    states, ref_states (..., 5) [world frame]; lengths, widths broadcastable to (...) [m].
    Returns two tensors (..., rows, cols), differentiable w.r.t. states.
    """
    _check_last(states, 5, "states")
    _check_last(ref_states, 5, "ref_states")
    spec = config.raster
    dtype = states.dtype
    lengths = torch.as_tensor(lengths, dtype=dtype, device=states.device).expand(states.shape[:-1])
    widths = torch.as_tensor(widths, dtype=dtype, device=states.device).expand(states.shape[:-1])
    fwd, left = spec.pixel_offsets(dtype=dtype, device=states.device)
    c, s, e1, e2 = (q[..., None, None] for q in pose_in_reference(states, ref_states, lengths))
    f = fwd[:, None]
    lft = left[None, :]
    b1 = c * f + s * lft - e1
    b2 = -s * f + c * lft - e2
    dx, dy = safety_extents(states[..., 4], lengths, widths, config)
    return mask_values(
        b1,
        b2,
        dx[..., None, None],
        dy[..., None, None],
        lengths[..., None, None],
        widths[..., None, None],
        config.alpha,
    )


def discount_weights(steps: int, gamma: float, dtype=torch.float32, device=None) -> torch.Tensor:
    """gamma^(t+1) / T for t = 0..T-1: the discounted mean over the horizon, (T,)."""
    t = torch.arange(1, steps + 1, dtype=dtype, device=device)
    return torch.as_tensor(gamma, dtype=dtype).pow(t) / steps


def jerk_cost(actions: torch.Tensor) -> torch.Tensor:
    """(1/T) sum_{t=1}^{T-1} |a_t - a_{t-1}|^2: actions (..., T, 2) -> (...)."""
    d = actions[..., 1:, :] - actions[..., :-1, :]
    return (d * d).sum(dim=(-2, -1)) / actions.shape[-2]


def km_cost(
    states: torch.Tensor,
    ref_states: torch.Tensor,
    frames: torch.Tensor,
    lengths: torch.Tensor,
    widths: torch.Tensor,
    actions: torch.Tensor,
    config: KmCostConfig = KmCostConfig(),
) -> dict[str, torch.Tensor]:
    """The paper's C^km of a planned trajectory (module docstring), by dense masks and autograd.

    states (B, T, 5): KM states after each action [world frame]; ref_states (B, T, 5): the poses the
    frames are centred on; frames (B, T, 3|4, rows, cols) float in [0, 1]; lengths, widths (B,) [m];
    actions (B, T, 2) in the units the jerk is measured in.  Returns a dict of (B,) tensors: the raw
    terms "proximity", "lane", "offroad", "jerk", "destination" and the weighted "total".
    Differentiable w.r.t. states and actions (not w.r.t. ref_states, which are detached).
    This is the reference implementation; `ppuu.mpc` evaluates the same function sparsely.
    """
    if states.dim() != 3:
        raise ValueError(f"states: expected (B, T, 5), got {tuple(states.shape)}")
    _check_last(states, 5, "states")
    if ref_states.shape != states.shape:
        raise ValueError(f"ref_states: shape {tuple(ref_states.shape)} != states' {tuple(states.shape)}")
    if actions.shape != states.shape[:-1] + (2,):
        raise ValueError(f"actions: expected {tuple(states.shape[:-1]) + (2,)}, got {tuple(actions.shape)}")
    spec = config.raster
    check_frames(frames, spec, tuple(states.shape[:2]))
    dtype = states.dtype
    B, T = states.shape[:2]
    lengths = torch.as_tensor(lengths, dtype=dtype, device=states.device).reshape(B, 1).expand(B, T)
    widths = torch.as_tensor(widths, dtype=dtype, device=states.device).reshape(B, 1).expand(B, T)

    car, side = km_masks(states, ref_states, lengths, widths, config)  # (B, T, rows, cols)
    img = frames[:, :, :3].to(dtype).pow(config.image_power)
    raw = torch.stack(
        [
            (car * img[:, :, CH_VEHICLES]).sum(dim=(-2, -1)),
            (side * img[:, :, CH_LANES]).sum(dim=(-2, -1)),
            (side * img[:, :, CH_OFFROAD]).sum(dim=(-2, -1)),
        ],
        dim=-1,
    )  # (B, T, 3)
    if config.normalise:
        z_car, z_side = mask_areas(states[..., 4], lengths, widths, config)
        raw = raw / torch.stack([z_car, z_side, z_side], dim=-1)
    disc = discount_weights(T, config.gamma, dtype=dtype, device=states.device)
    mask_terms = config.mask_scale * (raw * disc[:, None]).sum(dim=1)  # (B, 3)
    out = {
        "proximity": mask_terms[:, 0],
        "lane": mask_terms[:, 1],
        "offroad": mask_terms[:, 2],
        "jerk": jerk_cost(actions),
        "destination": -(states[:, -1, 0] - states[:, 0, 0]),
    }
    w = config.weights
    out["total"] = sum(w[k] * out[k] for k in KM_TERMS)
    return out
