"""The timing code behind `bench.py`: the co-simulation's figures (`cosim_suite`), highway-env beside
it (`highway`), the split and MPC ratios (`extras`) and issue 19's targets (`targets`).  Timing code
lives here and in `ppuu.bench`, never inside the modules it measures."""
