"""One episode from Python: `cosim.run_episode(controller, slot=..., traffic=...)` -> its record.

The command line's path in one call: every input checked as `i80-cosim run` checks it (`cosim.runtime.specs`,
an `InputError` with the same one line before anything runs), the episode key built as
`cosim/cli/run_cosim.py`'s `prepare` builds it (the world's data identity, the protocol's step cap), and
the episode run in this process as a batch runs it (`cosim.eval.evaluate.run_task`), so the record is the one
`i80-cosim run` would write for that key.  Nothing is written: `cosim.runtime.results.save_result(path,
record)` appends it to a JSONL file.

    import cosim
    r = cosim.run_episode("idm", traffic="sumo", seed=1)
    r = cosim.run_episode("mypkg.brake:Brake,decel=3", vehicle_id=123)    # a plugin, with an option
    r = cosim.run_episode(Brake(), max_steps=50)                        # an instance
    print(r.outcome, r.distance_m)

The command line runs with one torch thread (`torch.set_num_threads(1)`); this call leaves the thread
count alone, and a learned controller's last bits can depend on it.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from cosim.errors import InputError

if TYPE_CHECKING:
    from cosim.runtime.results import EpisodeResult

DEFAULT_SLOT = "0500-0515"
"""The bundled slot (`i80-cosim run --slot`'s default)."""


def run_episode(controller, *, slot: str = DEFAULT_SLOT, traffic: str = "replay",
                vehicle_id: int | None = None, seed: int = 0, options: str = "", predictor: str = "",
                protocol: str = "strict", max_steps: int | None = None, sumo: str = "",
                data: str | Path | None = None, start_frame: int | None = None) -> EpisodeResult:
    """Run one episode and return its record (`cosim.runtime.results.EpisodeResult`).

    controller: a catalog name ('idm'), a spec as `--controller` takes it ('cfm-km-pl@ckpt.safetensors',
        'mypkg.brake:Brake,decel=3', an entry point's name), or a controller instance (`reset`, `act`;
        its key names its class as 'module:Class#CODEHASH', and `options` / `predictor` do not apply:
        an instance comes configured, so its key is a label, not the identity of its settings).
    slot: NGSIM slot name (a bundled slot, or one with a trajectories file in `data`).
    traffic: the traffic mix, as `--traffic` ('replay', 'sumo', 'replay:0.5,idm:0.5', ...).
    vehicle_id: the ego (None: the slot's first episode vehicle, `World.pick_vehicles(slot, 1)`).
    seed: SUMO's seed, the traffic assignment's and a stochastic controller's.
    options, predictor: as `--options` and `--predictor` (a spec's controller only).
    protocol: 'strict', 'ppuu' or 'v' (`cosim.runtime.protocols`); max_steps: the step cap (None: the
    protocol's). sumo: SUMO overrides as `--sumo`; data: a directory of trajectories-<slot>.txt (None:
    bundled). start_frame: the ego's first frame (None: its first logged frame).

    InputError (one line) for unusable input, before the episode starts; an episode that fails is a
    record with outcome 'error' and its `error`, as in a batch."""
    from cosim.eval.evaluate import Task, run_task
    from cosim.runtime import specs
    from cosim.runtime.episode import Episode, EpisodeConfig
    from cosim.runtime.keys import episode_key
    from cosim.runtime.results import EpisodeResult
    from cosim.runtime.world import get_world

    protocol = specs.validate_protocols(protocol)[0]
    cap = specs.check_max_steps(max_steps, [protocol])[protocol]
    specs.check_count("seed", seed, 0)
    instance = not isinstance(controller, str)
    if instance:
        name = _instance_name(controller)
        if options or predictor:
            raise InputError(f"controller {name}: options and predictor configure a controller built from a "
                             f"spec; an instance comes configured")
        spec = specs.ControllerSpec(name)
    else:
        spec = specs.validate_controller(controller, options, predictor)
    traffic = specs.parse_traffic(traffic)
    specs.check_oracle(spec, traffic)
    specs.validate_sumo(sumo)
    specs.check_data_dir(None if data is None else str(data))
    world = get_world(data)
    specs.check_slot(world, slot)
    if vehicle_id is None:
        vehicle_id = world.pick_vehicles(slot, 1)[0]
    specs.check_vehicles(world, slot, [vehicle_id])
    if start_frame is None:
        start_frame = int(world.log(slot).track(vehicle_id).frames[0])
    key = episode_key(world, slot, vehicle_id, start_frame, spec, traffic, seed=seed, sumo=sumo,
                      protocol=protocol, max_steps=cap)
    config = EpisodeConfig(max_steps=cap)
    task = Task(key, config, None if data is None else str(data), spec.factory_options())
    if not instance:
        return run_task(task)
    try:
        episode = Episode(world, task.key, controller, config)
    except Exception as exc:  # as run_task: a key the episode cannot start is a record, not a crash
        return EpisodeResult.failed(task.key, f"{type(exc).__name__}: {exc}")
    return episode.run()


def _instance_name(controller) -> str:
    """An instance's key name: 'module:Class#CODEHASH' of its class (no hash where its module has no
    file).  InputError if it is no controller."""
    from ppuu.control.catalog import PluginError, code_hash

    cls = type(controller)
    name = f"{cls.__module__}:{cls.__qualname__}"
    missing = [m for m in ("reset", "act") if not callable(getattr(controller, m, None))]
    if missing:
        raise InputError(f"controller {name}: not a controller (no {' or '.join(missing)}; "
                         f"ppuu.control.base.Controller)")
    try:
        digest = code_hash(name)
    except PluginError:  # a module that cannot be imported again by name: the class alone names it
        digest = ""
    return f"{name}#{digest}" if digest else name
