"""The one place an `EpisodeKey` is made from what a front end parsed: specs and the world's identity.

Every front end (run, evaluate, table1, `cosim.run_episode`, the stress scenarios, closed-loop
validation, the env, the benchmarks) validates its specs once (`cosim.runtime.specs.validate_controller`,
`parse_traffic`) and hands the objects here, so that a key's fields mean the same thing wherever it is
made: the controller's canonical name, the hash of the weights it loads (`CheckpointRef.key_hash`, the
shipped default's for a controller given without a path), its options and predictor, the canonical
traffic text, the data identity of the slot and the net (`World.identity`), the step cap and the
protocol.  The key's fields themselves are defined once, in `cosim.runtime.results.EpisodeKey`.
"""

from __future__ import annotations

from cosim.runtime.results import EpisodeKey
from cosim.runtime.specs import ControllerSpec, TrafficSpec


def episode_key(world, slot: str, vehicle_id: int, start_frame: int | None, controller: ControllerSpec,
                traffic: TrafficSpec | None = None, *, seed: int = 0, sumo: str = "",
                protocol: str = "strict", max_steps: int | None = None) -> EpisodeKey:
    """The key of the episode of ego `vehicle_id` from frame `start_frame` in `slot` of `world`.

    controller: a validated spec (or `ControllerSpec(label)` for a controller the key only labels: an
        instance, the env's external agent, a benchmark's recorder).
    traffic: a validated mix (None: replay), carried as its canonical text (a scripted scenario, whose
        vehicles' drivers are its own, labels it `TrafficSpec.label('scenario')`).
    seed: SUMO's, the traffic assignment's and a stochastic controller's; sumo: SUMO overrides
        'name=value,...' (validated); protocol: `cosim.runtime.protocols` name; max_steps: the step cap in
        controlled steps (None: filled from the episode's config by `cosim.eval.evaluate.Task`)."""
    start = None if start_frame is None else int(start_frame)
    return EpisodeKey(slot, int(vehicle_id), controller.name, "replay" if traffic is None else traffic.text,
                      int(seed), start, checkpoint=controller.checkpoint,
                      predictor=controller.predictor, options=controller.options, sumo=sumo,
                      max_steps=max_steps, protocol=protocol, **world.identity(slot))
