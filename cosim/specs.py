"""Every user-given spec, parsed and validated once, before any episode runs.

The front ends (`scripts/run_cosim.py`, `scripts/evaluate.py`, the gymnasium env) call these and turn an
`InputError` into one line on stderr and exit status 2, with no record written.  What is checked:

* controller: `NAME` or `NAME@CHECKPOINT` (a registered controller; the checkpoint file must exist and
  the controller must take one), its `--options` (fields of the config dataclasses the controller
  declares, values readable as the field's type, numbers finite) and its predictor;
* traffic: `NAME[:SHARE],...` with NAME replay, sumo or a controller spec, shares finite and >= 0
  (`cosim.traffic.base.TrafficMix.parse`); traffic controllers must not need the log's future;
* SUMO overrides (`--sumo`, `cosim.sumo.parse_sumo_overrides`);
* counts (`--episodes`, `--workers`, `--max-steps`, `--seed`);
* data: the `--data` directory, the slot (a known slot name, or a trajectories file in `--data`), the
  `--vehicle` ids (in the slot's log, with enough frames for the context);
* output: `--out` must be a writable file (not a directory; its directory writable).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from cosim.errors import InputError
from ppuu.observation import CONTEXT


@dataclass(frozen=True)
class ControllerSpec:
    """A validated controller spec."""

    name: str
    """Registered controller name."""
    checkpoint_path: str = ""
    """The checkpoint file of a `name@path` spec ('' for none)."""
    checkpoint: str = ""
    """Its sha256, first 16 hex digits (what the episode key holds; '' for none)."""
    options: str = ""
    """Controller overrides 'name=value,...' (validated)."""
    predictor: str = ""
    """Environment predictor ('' where the controller takes none)."""

    def factory_options(self) -> tuple[tuple[str, object], ...]:
        """Extra factory arguments for `cosim.evaluate.Task.controller_options`."""
        return (("checkpoint", self.checkpoint_path),) if self.checkpoint_path else ()


def file_hash(path: str | Path, digits: int = 16) -> str:
    """The first `digits` hex digits of the file's sha256."""
    from ppuu.checkpoints import sha256_file

    return sha256_file(path)[:digits]


def validate_controller(spec: str, options: str = "", predictor: str = "", flag: str = "--controller"
                        ) -> ControllerSpec:
    """Parse and check `NAME[@CHECKPOINT]` with its options and predictor (predictor: applied only where
    the controller takes one)."""
    import inspect

    from cosim.controller_factory import parse_options
    from ppuu.controllers import all_controllers, configure, takes_checkpoint

    registry = all_controllers()
    name, at, path = spec.strip().partition("@")
    if name not in registry:
        raise InputError(f"{flag} {spec!r}: unknown controller; available: {', '.join(sorted(registry))}")
    checkpoint = ""
    if at:
        if not takes_checkpoint(name):
            raise InputError(f"{flag} {spec!r}: controller {name!r} takes no checkpoint")
        if not Path(path).is_file():
            raise InputError(f"{flag} {spec!r}: checkpoint {path!r} is not a file")
        checkpoint = file_hash(path)
    parsed = parse_options(options)
    try:
        configure(name, parsed)
    except ValueError as exc:
        raise InputError(f"--options {options!r}: {exc}") from None
    params = inspect.signature(registry[name]).parameters
    if "predictor" in params:
        predictor = predictor or "constant-velocity"
        known = _predictors()
        if predictor.startswith(("dfm-km@", "dfm-km+map@")):  # a learned DFM-KM model: must resolve
            from ppuu.models.predictor import canonical

            try:
                predictor = canonical(predictor)  # NAME#HASH: records of other weights never mix
            except ValueError as exc:
                raise InputError(f"--predictor {predictor!r}: {exc}") from None
        elif predictor not in known:
            raise InputError(f"--predictor {predictor!r}: unknown; available: {', '.join(known)}")
    else:
        predictor = ""
    canonical = ",".join(f"{k}={v}" for k, v in parsed.items())
    return ControllerSpec(name, path if at else "", checkpoint, canonical, predictor)


def _predictors() -> tuple[str, ...]:
    """The planners' environment predictors (`ppuu.planning.PREDICTORS` where it is defined)."""
    import ppuu.planning

    return tuple(getattr(ppuu.planning, "PREDICTORS", ("constant-velocity", "oracle")))


def validate_traffic(text: str) -> str:
    """The traffic mix text, checked (`TrafficMix.parse`); traffic controller specs are checked like
    `--controller` (checkpoints exist, no oracle).  Learned-policy items are made canonical,
    'cfm-km-pl' -> 'cfm-km-pl@cfm-km-pl-cpu-s1#HASH' (`ppuu.policies.canonical_policy`), so the episode
    key (and each record) names the checkpoint and its weights: results of a retrained checkpoint never
    mix with the old ones on resume."""
    from cosim.traffic.base import PROVIDERS, TrafficMix
    from ppuu.models.policy import METHODS

    TrafficMix.parse(text)
    items = []
    for item in (t.strip() for t in text.split(",")):
        head, sep, share = item.rpartition(":")
        name = head.strip() if sep else item
        base, _, ref = name.partition("@")
        if base in METHODS:
            from ppuu.checkpoints import CheckpointError
            from ppuu.policies import canonical_policy

            try:
                name = canonical_policy(base, ref)
            except CheckpointError as exc:
                raise InputError(f"--traffic {item!r}: {exc}") from None
            validate_controller(base, flag="--traffic")  # the controller itself (its checkpoint: above)
        elif name not in PROVIDERS:
            validate_controller(name, flag="--traffic")
        items.append(f"{name}:{share.strip()}" if sep else name)
    out = ",".join(items)
    try:
        TrafficMix.parse(out)
    except InputError:  # e.g. 'cfm-km-pl' and 'cfm-km-pl@cfm-km-pl-cpu-s1' are the same item
        raise InputError(f"--traffic {text!r}: names one checkpoint twice (canonical: {out!r})") from None
    return out


def check_oracle(spec: ControllerSpec, traffic: str) -> None:
    """The oracle predictor needs every other vehicle replayed (it reads their logged future)."""
    from cosim.traffic.base import TrafficMix

    if spec.predictor == "oracle":
        names = [n for n, s in TrafficMix.parse(traffic).fractions if s > 0]
        if names != ["replay"]:
            raise InputError(f"--predictor oracle needs --traffic replay (the log's future), got {traffic!r}")


def validate_sumo(text: str) -> str:
    from cosim.sumo import SumoConfig, parse_sumo_overrides

    parse_sumo_overrides(text, SumoConfig())
    return text


def check_count(flag: str, value: int, minimum: int = 1) -> int:
    if value < minimum:
        raise InputError(f"{flag} {value}: must be >= {minimum}")
    return value


def check_data_dir(path: str | None) -> None:
    if path is None:
        return
    p = Path(path)
    if not p.is_dir():
        raise InputError(f"--data {path}: no such directory" if not p.exists() else
                         f"--data {path}: not a directory")


def check_slot(world, slot: str) -> None:
    """The slot must be a known slot name (bundled data) or have a trajectories file in --data."""
    if world.data_dir is None:
        from cosim.record import slot_spec

        try:
            slot_spec(slot)
        except ValueError as exc:
            raise InputError(f"--slot {slot!r}: {exc}") from None
    else:
        world.slot_path(slot)  # SlotFileMissing is an InputError


def check_vehicles(world, slot: str, vehicles) -> None:
    log = world.log(slot)
    for vid in vehicles:
        if int(vid) not in log.tracks:
            raise InputError(f"--vehicle {vid}: not in the log of slot {slot} ({len(log.tracks)} vehicles, "
                             f"ids {min(log.tracks)}..{max(log.tracks)})")
        if len(log.track(vid).frames) < CONTEXT + 2:
            n = len(log.track(vid).frames)
            raise InputError(f"--vehicle {vid}: logged for {n} frames in slot {slot}, fewer than the "
                             f"{CONTEXT + 2} an episode needs")


def check_out(path: str | None, flag: str = "--out") -> None:
    """`path` must be a file we can append to: not a directory, in a directory we can write (tried
    with a temporary file, since permission bits say nothing for root or a read-only file system)."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{flag} {path}: is a directory (expected a JSONL file)")
    if p.exists():
        try:
            with open(p, "a", encoding="utf-8"):
                pass
        except OSError as exc:
            raise InputError(f"{flag} {path}: cannot append ({exc.strerror})") from None
        return
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{flag} {path}: {parent} is not a directory")
    try:
        if p.parent.exists():
            fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=".write-test-")
            os.close(fd)
            os.unlink(tmp)
        elif not os.access(parent, os.W_OK):
            raise PermissionError(13, "Permission denied")
        else:
            fd, tmp = tempfile.mkstemp(dir=parent, prefix=".write-test-")
            os.close(fd)
            os.unlink(tmp)
    except OSError as exc:
        raise InputError(f"{flag} {path}: cannot write there ({exc.strerror})") from None
