import torch, time, numpy as np
torch.set_num_threads(1)
from ppuu.mpc import *
from ppuu.mpc import _bench_scene
mpc = DfmKmMpc()
ego, ref, frames, l, w = _bench_scene(1)
mean,std=mpc._stats(torch.float32,None)
def tm(name, f, n=100, rep=7):
    f(); best=1e9
    for _ in range(rep):
        t=time.thread_time()
        for _ in range(n): f()
        best=min(best,(time.thread_time()-t)/n*1e6)
    print(f"{name:30s} {best:8.1f} us")
tm("check", lambda: mpc._check(ego, ref, frames, l, w, None))
tm("build", lambda: SparseKmObjective(ego, ref, frames, l, w, mpc.config.cost, mean, std, 0.1, workspace=mpc._workspace), 10)
obj=SparseKmObjective(ego, ref, frames, l, w, mpc.config.cost, mean, std, 0.1, workspace=mpc._workspace)
z=np.zeros((1,2,30),np.float32)
tm("forward", lambda: obj._forward(z))
tm("pixels", obj._pixels_grad, 100)
tm("grad_np", lambda: obj._grad_np(z), 100)
tm("optimise27", lambda: obj._optimise_np(z,27,0.48,1.0), 3)
tm("terms", lambda: obj.terms(torch.zeros(1,2,30)), 20)
tm("plan", lambda: mpc.plan(ego, ref, frames, l, w), 3)
torch.set_flush_denormal(True)
print("flush denormal")
tm("optimise27", lambda: obj._optimise_np(z,27,0.48,1.0), 3)
tm("plan", lambda: mpc.plan(ego, ref, frames, l, w), 3)
torch.set_flush_denormal(False)
zz = obj._optimise_np(z,27,0.48,1.0)
tm("grad at final z", lambda: obj._grad_np(zz), 100)
tm("pixels at final z", obj._pixels_grad, 100)
obj._forward(zz); obj._masks()
r=obj._r; print("tiny r", ((r>0)&(r<1e-30)).sum().item())
