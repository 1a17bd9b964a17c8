import torch,time,sys
torch.set_num_threads(1)
from ppuu.mpc import *
from ppuu.mpc import _bench_scene
for fl in [2,0]:
    m=DfmKmMpc()
    e,r,f,l,w=_bench_scene(1, first_lane=fl)
    m.plan(e,r,f,l,w)
    ts=[]
    for _ in range(60):
        t=time.thread_time(); m.plan(e,r,f,l,w); ts.append(time.thread_time()-t)
    ts.sort()
    print('lane',fl, f"cpu min {ts[0]*1e3:.2f} p25 {ts[15]*1e3:.2f} median {ts[30]*1e3:.2f} ms")
