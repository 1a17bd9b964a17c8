"""Benchmarks of the learning side: timings only, nothing here is on a controller's or a trainer's path.

`raster` the rasteriser (`bench_rasteriser`, and `jam_scene`, the dense jam it renders, which the tests
use too), `mpc` the DFM-KM MPC optimiser (`bench_mpc` on the synthetic scene `_bench_scene`), `policy` the
policy controllers (`bench_policy`, `profile_policy`), `forward` the forward models
(`bench_forward_models`), `dataset` the learning-data loader (`bench_loader`).  The co-simulation's
figures, which run SUMO, are cosim.bench.cosim_suite's (`scripts/bench.py`).
"""
