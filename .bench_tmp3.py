import torch, time, numpy as np
torch.set_num_threads(1)
from ppuu.mpc import *
from ppuu.mpc import _bench_scene
mpc = DfmKmMpc()
ego, ref, frames, l, w = _bench_scene(1)
mean,std=mpc._stats(torch.float32,None)
obj=SparseKmObjective(ego, ref, frames, l, w, mpc.config.cost, mean, std, 0.1, workspace=mpc._workspace)
def tm(name, f, n=200, rep=5):
    f(); best=1e9
    for _ in range(rep):
        t=time.thread_time()
        for _ in range(n): f()
        best=min(best,(time.thread_time()-t)/n*1e6)
    return best
z0=np.zeros((1,2,30),np.float32)
zz = obj._optimise_np(z0,27,0.48,1.0)
for name, z in [("z0", z0), ("zfinal", zz)]:
    obj._forward(z)
    b, r, m, t, pc = obj._b, obj._r, obj._m, obj._t, obj.pc
    res = {}
    res['bmm'] = tm('bmm', lambda: torch.bmm(obj.w_t, obj.xy_t, out=b))
    res['abs'] = tm('abs', lambda: torch.abs(b, out=r))
    res['sub'] = tm('sub', lambda: torch.sub(obj.dk_t, r, out=r))
    res['clamp'] = tm('clamp', lambda: r.clamp_min(0.0))
    torch.abs(b, out=r); torch.sub(obj.dk_t, r, out=r).clamp_min_(0.0)
    rx, ry = r[:, 0], r[:, 1]
    res['mul'] = tm('mul', lambda: torch.mul(rx, ry, out=m))
    res['mulgw'] = tm('mulgw', lambda: torch.mul(m, obj.gw_t))
    res['bclamp'] = tm('bclamp', lambda: b.clamp(-1e-4, 1e-4))
    bb = b.clamp(-1e-4,1e-4)
    res['mul_b'] = tm('mulb', lambda: torch.mul(t, bb[:, 0]))
    res['bmm2'] = tm('bmm2', lambda: torch.bmm(bb, obj.xy_t.transpose(1, 2), out=obj.h_t))
    print(name, {k: round(v,1) for k,v in res.items()})
    print("  zero frac r", (r==0).float().mean().item(), "m==0", (m==0).float().mean().item())
