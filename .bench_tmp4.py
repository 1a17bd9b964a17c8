import torch, time, numpy as np
torch.set_num_threads(1)
from ppuu.mpc import *
from ppuu.mpc import _bench_scene
mpc = DfmKmMpc()
ego, ref, frames, l, w = _bench_scene(1)
mean,std=mpc._stats(torch.float32,None)
obj=SparseKmObjective(ego, ref, frames, l, w, mpc.config.cost, mean, std, 0.1, workspace=mpc._workspace)
def tm(f, n=100, rep=5):
    f(); best=1e9
    for _ in range(rep):
        t=time.thread_time()
        for _ in range(n): f()
        best=min(best,(time.thread_time()-t)/n*1e6)
    return best
z0=np.zeros((1,2,30),np.float32)
zz = obj._optimise_np(z0,27,0.48,1.0)
for i in range(3):
    print("z0", round(tm(lambda: obj._grad_np(z0)),1), "zf", round(tm(lambda: obj._grad_np(zz)),1), "z0 pix", round(tm(lambda: (obj._forward(z0), obj._pixels_grad())),1), "zf pix", round(tm(lambda: (obj._forward(zz), obj._pixels_grad())),1))
