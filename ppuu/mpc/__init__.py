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

*A property of the method.*  The frames are fixed for the zero-action reference.  When that
reference drives through an obstacle within the horizon (for a stopped car at the raster's edge,
36 m ahead, a closing speed above ~12 m/s), the later frames show the obstacle behind the ego; M^car
is symmetric, so the descent from z = 0 can be pulled through it (accelerate) instead of stopping.
An obstacle that stays ahead in the reference frames makes the plan brake (tested).  Likewise M^side
reaches d_y = w/2 + 3.7 m sideways, so an ego in a lane next to the off-road area is pushed one lane
away from it.

Layout, one module per job:

* `ppuu.mpc.config`: `DfmKmMpcConfig` (the hyper-parameters; the action normalisation) and `PlanResult`;
* `ppuu.mpc.sparse`: `SparseKmObjective`, C^km and its hand-written gradient at the frames' non-zero pixels
  (the default backend; how it is computed and what it costs);
* `ppuu.mpc.planner`: `DfmKmMpc`, the descent with either backend (sparse or the autograd reference).

The names are importable from `ppuu.mpc` itself, as callers always did.
"""

from ppuu.mpc.config import DfmKmMpcConfig, PlanResult
from ppuu.mpc.planner import DfmKmMpc
from ppuu.mpc.sparse import SparseKmObjective

__all__ = ["DfmKmMpc", "DfmKmMpcConfig", "PlanResult", "SparseKmObjective"]
