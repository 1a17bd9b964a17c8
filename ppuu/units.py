"""Units and the time step, defined once for the learning side and the co-simulation (no torch here, so
the NGSIM reader imports them without importing torch)."""

DT = 0.1
"""Time step [s]: NGSIM's 10 Hz frame, SUMO's --step-length, the kinematic model's step."""

FOOT = 0.3048
"""Metres per foot (NGSIM's length unit)."""

ACTION_MEAN = (0.0, 0.0)
"""Mean of the action (a0 [m/s^2], a1 [rad/s]) in the z-scoring of the planners and the policies' outputs."""

ACTION_STD = (1.0, 0.05)
"""Std of the same: chosen, not fitted (the learning data's own 0.33 m/s^2, 0.012 rad/s would cap a
+-3 std clamp at 1 m/s^2 of braking and a 0.035 rad/s turn: no escape from a braking leader); the +-3 std
clamp then bounds an action to +-3 m/s^2, +-0.15 rad/s.  One definition for DfmKmMpcConfig,
CfmKmMpcConfig and PolicyTrainConfig."""
