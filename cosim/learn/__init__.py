"""Learning from the co-simulation: the per-vehicle learning episodes of a slot (`log_episodes`) and the
dataset directory built of them (`dataset_build`), the train/val/test egos (`egos`, with the committed
list `cosim/data/test-egos.json`), closed-loop validation while a policy trains (`closed_loop`), DAgger
with a planner as teacher (`dagger`) and reinforcement learning on `cosim/I80-v0` (`rl`)."""
