"""Units and the time step, defined once for the learning side and the co-simulation (no torch here, so
the NGSIM reader imports them without importing torch)."""

DT = 0.1
"""Time step [s]: NGSIM's 10 Hz frame, SUMO's --step-length, the kinematic model's step."""

FOOT = 0.3048
"""Metres per foot (NGSIM's length unit)."""
