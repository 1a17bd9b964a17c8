"""A traffic provider of the test suite's own: the log replayed under another name, registered with the
one line `PROVIDERS["frozen"] = "frozen_traffic:FrozenProvider"`
(tests/cosim/sim/test_provider_registry.py)."""

from cosim.sim.traffic.replay import ReplayProvider


class FrozenProvider(ReplayProvider):
    """Replays its vehicles as `ReplayProvider` does; only its name differs."""

    name = "frozen"
