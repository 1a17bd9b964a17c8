import torch, time, numpy as np
torch.set_num_threads(1)
from ppuu.mpc import *
from ppuu.mpc import _bench_scene
mpc = DfmKmMpc()
ego, ref, frames, l, w = _bench_scene(1)
mean,std=mpc._stats(torch.float32,None)
def tm(f, n=100, rep=5):
    f(); best=1e9
    for _ in range(rep):
        t=time.thread_time()
        for _ in range(n): f()
        best=min(best,(time.thread_time()-t)/n*1e6)
    return best
z0=np.zeros((1,2,30),np.float32)
for keep in [24, 16, 8, 4, 1]:
    f = frames.clone(); f[..., keep:] = 0
    obj=SparseKmObjective(ego, ref, f, l, w, mpc.config.cost, mean, std, 0.1, workspace=mpc._workspace)
    print(keep, "P", obj.padded, "pix", round(tm(obj._pixels_grad),1), "grad", round(tm(lambda: obj._grad_np(z0)),1))
