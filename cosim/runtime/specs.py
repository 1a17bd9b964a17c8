"""Every user-given spec, parsed and validated once, before any episode runs.

The front ends (`scripts/run_cosim.py`, `scripts/evaluate.py`, the gymnasium env) call these and turn an
`InputError` into one line on stderr and exit status 2, with no record written.  The results are typed
specs (`ControllerSpec`, `TrafficSpec`), parsed once here and carried as objects:
`cosim.runtime.keys.episode_key` makes the episode key from them, the task carries the controller's
`CheckpointRef` to the worker's factory (`cosim.runtime.controller_factory`), which checks the file still
holds the weights the key names. What is checked:

* controller: `NAME` or `NAME@CHECKPOINT`, optionally followed by `,OPTION=VALUE...` (a registered
  controller, or a plugin `module:Class` / entry-point name: importable, a controller; the checkpoint
  file must exist and the controller must take one), its `--options` (fields of the config dataclasses
  the controller declares, values readable as the field's type, numbers finite and inside the field's
  declared range, `ppuu.bounds`) and its predictor;
* traffic: `NAME[:SHARE],...` with NAME replay, sumo or a controller spec, shares plain decimal numbers
  >= 0 (`cosim.sim.traffic.base.TrafficMix.parse`); traffic controllers must not need the log's future;
  -> a `TrafficSpec` (`parse_traffic`) whose items hold their resolved checkpoints;
* checkpoints: every checkpoint a run will load (named by `--controller`, `--predictor` or `--traffic`,
  and the shipped default of a controller given without one) is resolved to a
  `ppuu.checkpoint_ref.CheckpointRef` (the file and its weights' hash: one convention for keys and
  names) and loaded here once, as the episode will load it: JSON, weights, the model built from the
  config and the weights checked against it (`check_checkpoint`).  A config that disagrees with its
  weights, a truncated or unreadable file, a symlink loop, bad JSON: one line naming the flag and the
  file, before any episode;
* SUMO overrides (`--sumo`, `cosim.sim.sumo.parse_sumo_overrides`);
* counts (`--episodes`, `--workers`, `--max-steps`, `--seed`);
* the evaluation protocol (`--protocol strict|ppuu|v`, `cosim.runtime.protocols`) and the step cap it implies;
* data: the `--data` directory, the slot (a known slot name, or a trajectories file in `--data`), the
  `--vehicle` ids (in the slot's log, with enough frames for the context);
* output: `--out` must be a writable file (not a directory; its directory writable);
* the run's means: `--gui` needs a display (`check_gui`), `--backend ray` needs Ray installed
  (`check_backend`).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from cosim.errors import InputError
from ppuu.checkpoint_ref import KEY_DIGITS, CheckpointRef
from ppuu.observation import CONTEXT


@dataclass(frozen=True)
class ControllerSpec:
    """A validated controller spec: what a key names and what the worker's factory builds from it."""

    name: str
    """Controller name: a catalog name, or a plugin's canonical 'module:Class#CODEHASH'
    (`ppuu.control.catalog.canonical`)."""
    ref: CheckpointRef | None = None
    """The checkpoint it loads (`ppuu.checkpoint_ref`): the file of a `name@path` spec, or the shipped
    default of a controller given without one, resolved as traffic's are, so `cfm-km-pl` and
    `cfm-km-pl@<its shipped file>` are one key and a retrained default is another; None for a
    controller without a checkpoint."""
    options: str = ""
    """Controller overrides 'name=value,...' (validated)."""
    predictor: str = ""
    """Environment predictor ('' where the controller takes none)."""

    @property
    def checkpoint(self) -> str:
        """What `EpisodeKey.checkpoint` holds: the weights' hash (`CheckpointRef.key_hash`), '' for none."""
        return self.ref.key_hash if self.ref is not None else ""

    @property
    def checkpoint_path(self) -> str:
        """The checkpoint file it loads ('' for none)."""
        return str(self.ref.path) if self.ref is not None else ""

    def factory_options(self) -> tuple[tuple[str, object], ...]:
        """Extra factory arguments for `cosim.eval.evaluate.Task.controller_options`: the `CheckpointRef`
        itself, default or given, so the worker loads the file the key names and checks it still holds
        those weights (`cosim.runtime.controller_factory.controller_kwargs`)."""
        return (("checkpoint", self.ref),) if self.ref is not None else ()


@dataclass(frozen=True)
class TrafficItem:
    """One item of a traffic mix, resolved."""

    name: str
    """Its canonical name: 'replay', 'sumo', a controller ('idm'), a policy 'METHOD@REF#HASH'."""
    share: str = ""
    """The share as given ('' for none: the mix's default)."""
    controller: str = ""
    """The controller that drives it ('' for the providers replay and sumo)."""
    ref: CheckpointRef | None = None
    """A learned policy's checkpoint (None otherwise)."""

    @property
    def text(self) -> str:
        """'NAME[:SHARE]' as the mix's canonical text holds it."""
        return f"{self.name}:{self.share}" if self.share else self.name


@dataclass(frozen=True)
class TrafficSpec:
    """A validated traffic mix (`parse_traffic`): its items in the canonical order."""

    items: tuple[TrafficItem, ...]

    @property
    def text(self) -> str:
        """The canonical mix text, what `EpisodeKey.traffic` holds (e.g. 'replay:0.5,idm:0.5')."""
        return ",".join(item.text for item in self.items)

    def __str__(self) -> str:
        return self.text

    @classmethod
    def label(cls, name: str) -> TrafficSpec:
        """A spec that only names its traffic (a scripted scenario assigns its vehicles' drivers itself:
        'scenario'); not a mix `parse_traffic` accepts."""
        return cls((TrafficItem(name),))


def file_hash(path: str | Path, digits: int = KEY_DIGITS) -> str:
    """The first `digits` hex digits of the file's sha256 (`ppuu.checkpoint_ref`'s convention: an episode
    key's `checkpoint` for a checkpoint whose weights file this is)."""
    from ppuu.checkpoint_ref import weights_sha256

    return weights_sha256(path)[:digits]


_CHECKED: set[tuple] = set()
"""(controller, weights file id, JSON file id) of every checkpoint `check_checkpoint` loaded in this
process: a file named twice (by two flags, or by table1's grid for every cell) is loaded once."""

_LOAD_ERRORS = (ValueError, OSError, RuntimeError, KeyError, TypeError, AttributeError)
"""What a bad checkpoint raises while it loads (CheckpointError is a ValueError; torch's state-dict
errors are RuntimeErrors); safetensors' own error class is added where it is importable."""


def _file_id(path: Path) -> tuple | None:
    """(resolved path, mtime, size) of a file, None if it does not exist (its loader says so); other
    OSErrors (a symlink loop, no permission) propagate."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return (str(path.resolve()), st.st_mtime_ns, st.st_size)


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    text = " ".join(str(exc).split())
    return text if isinstance(exc, ValueError) else f"{type(exc).__name__}: {text}"


def check_checkpoint(flag: str, spec: str, name: str, path: str | Path) -> None:
    """Load controller `name`'s checkpoint `path` as an episode will (the controller's factory: the JSON,
    the weights, the model its config builds and the weights' fit to it), once per file per process.
    InputError '{flag} {spec!r}: checkpoint PATH: why' for anything that fails."""
    from ppuu import checkpoints
    from ppuu.control.catalog import make_controller

    errors = _LOAD_ERRORS
    try:
        from safetensors import SafetensorError

        errors = (*errors, SafetensorError)
    except ImportError:  # pragma: no cover
        pass
    try:
        wpath, jpath = checkpoints.paths(path)
        ident = (name, _file_id(wpath), _file_id(jpath))
        if ident in _CHECKED:
            return
        make_controller(name, checkpoint=str(path))
    except errors as exc:
        why = _one_line(exc)
        where = "" if str(Path(path).with_suffix("")) in why else f"checkpoint {path}: "
        raise InputError(f"{flag} {spec!r}: {where}{why}") from None
    _CHECKED.add(ident)


def validate_controller(spec: str, options: str = "", predictor: str = "", flag: str = "--controller"
                        ) -> ControllerSpec:
    """Parse and check `NAME[@CHECKPOINT][,OPTION=VALUE...]` with its options and predictor (predictor:
    applied only where the controller takes one).  NAME is a catalog name or a plugin: 'module:Class'
    (any importable module) or an entry point's name (`ppuu.control.catalog.entry`: imported and checked
    to be a controller here); the spec's name is then its canonical 'module:Class#CODEHASH' (what the
    episode key holds, and what a pool worker resolves again).  Options after the name add to `options`
    (one option in both is an error).  The checkpoint (given, or the controller's shipped default) and a
    learned predictor's forward model are loaded and checked here (`check_checkpoint`; a plugin's
    checkpoint file is hashed, not loaded: its format is its own)."""
    import inspect

    from cosim.runtime.controller_factory import parse_options
    from ppuu.checkpoint_ref import CheckpointError, resolve
    from ppuu.control.base import configure, takes_checkpoint
    from ppuu.control.catalog import PluginError, default_checkpoint, entry
    from ppuu.control.catalog import canonical as canonical_name

    head, _, inline = spec.strip().partition(",")
    name, at, path = head.strip().partition("@")
    name, path = name.strip(), path.strip()
    try:
        name = canonical_name(name)
        e = entry(name)
    except KeyError as exc:
        raise InputError(f"{flag} {spec!r}: unknown controller; {exc.args[0].partition('; ')[2]}") from None
    except PluginError as exc:
        raise InputError(f"{flag} {spec!r}: {exc}") from None
    factory = e.factory
    loads = None  # the checkpoint file the episodes will load: the given one, else the shipped default
    if at:
        if not takes_checkpoint(factory):
            raise InputError(f"{flag} {spec!r}: controller {name!r} takes no checkpoint")
        if not Path(path).is_file():
            raise InputError(f"{flag} {spec!r}: checkpoint {path!r} is not a file")
        loads = path
    elif takes_checkpoint(factory):
        try:
            loads = default_checkpoint(name)  # the key names the weights the default loads (review item a)
        except CheckpointError as exc:
            raise InputError(f"{flag} {spec!r}: {exc}") from None
    ref = None
    if loads is not None:
        if e.kind != "plugin":  # a plugin's file is hashed, not loaded: its format is its own
            check_checkpoint(flag, spec, name, loads)
        try:
            # Resolved as a traffic item's checkpoint is: the file and the weights it holds now.
            ref = resolve(e.checkpoint_kind, str(loads))
        except CheckpointError as exc:
            raise InputError(f"{flag} {spec!r}: {exc}") from None
    parsed = parse_options(inline, f"{flag} {spec!r}: options")
    given = parse_options(options)
    twice = sorted(set(parsed) & set(given))
    if twice:
        raise InputError(f"{flag} {spec!r} and --options {options!r} both set {', '.join(twice)}")
    parsed.update(given)
    try:
        configure(factory, parsed, name)
    except ValueError as exc:
        raise InputError(f"{f'{flag} {spec!r}' if inline else f'--options {options!r}'}: {exc}") from None
    params = inspect.signature(factory).parameters
    if "predictor" in params:
        predictor = predictor or "constant-velocity"
        known = _predictors()
        if predictor.startswith(("dfm-km@", "dfm-km+map@")):  # a learned DFM-KM model: must resolve
            from ppuu.control.predictors import canonical, load_checked

            try:
                load_checked(predictor)  # built and its weights checked (cached for the episodes)
                predictor = canonical(predictor)  # NAME#HASH: records of other weights never mix
            except _LOAD_ERRORS as exc:
                raise InputError(f"--predictor {predictor!r}: {_one_line(exc)}") from None
        elif predictor not in known:
            raise InputError(f"--predictor {predictor!r}: unknown; available: {', '.join(known)}")
    else:
        predictor = ""
    canonical = ",".join(f"{k}={v}" for k, v in parsed.items())
    return ControllerSpec(name, ref, canonical, predictor)


def split_method(text: str) -> tuple[str, str]:
    """An evaluate --methods item 'CONTROLLER[:PREDICTOR[:OPTIONS]]' -> (CONTROLLER, the rest).  A plugin
    path has a colon of its own ('module:Class:oracle'): the first colon ends CONTROLLER where the part
    before it is a catalog or entry-point name, else the second one does."""
    from ppuu.control.catalog import CATALOG, plugin_entry_points

    head, sep, rest = text.partition(":")
    if not sep or head in CATALOG or head in plugin_entry_points():
        return head, rest
    attr, _, rest = rest.partition(":")
    return f"{head}:{attr}", rest


def _predictors() -> tuple[str, ...]:
    """The planners' environment predictors (`ppuu.control.predictors.PREDICTORS`)."""
    from ppuu.control.predictors import PREDICTORS

    return PREDICTORS


def parse_traffic(text: str) -> TrafficSpec:
    """The traffic mix, checked (`TrafficMix.parse`) and resolved into a `TrafficSpec`, items in the
    canonical order (replay, sumo, then controllers by name: the order decides which car gets which
    driver).  Traffic controller specs are checked like `--controller` (checkpoints exist, no oracle).
    A learned policy's item is canonical, 'cfm-km-pl' -> 'cfm-km-pl@cfm-km-pl-cpu-s1#HASH'
    (`ppuu.control.policy.policy_ref`), so the episode key (and each record) names the checkpoint and its
    weights: results of a retrained checkpoint never mix with the old ones on resume."""
    from cosim.sim.traffic.base import PROVIDERS, TrafficMix, mix_order
    from ppuu.control.catalog import names

    TrafficMix.parse(text)
    items = []
    for item in (t.strip() for t in text.split(",")):
        head, sep, share = item.rpartition(":")
        name = head.strip() if sep else item
        base, _, given = name.partition("@")
        ref = None
        if base in names("policy"):
            from ppuu.control.policy import policy_ref

            try:
                ref = policy_ref(base, given)
            except _LOAD_ERRORS as exc:
                raise InputError(f"--traffic {item!r}: {_one_line(exc)}") from None
            check_checkpoint("--traffic", item, base, ref.path)  # loaded and checked, once per file
            name = f"{base}@{ref.canonical}"
        elif name not in PROVIDERS:
            validate_controller(name, flag="--traffic")
        items.append(TrafficItem(name, share.strip() if sep else "", "" if name in PROVIDERS else base, ref))
    # In the canonical order of `TrafficMix.parse` (replay, sumo, controllers by name): one key per mix.
    out = TrafficSpec(tuple(sorted(items, key=lambda i: mix_order((i.name, 0.0)))))
    try:
        TrafficMix.parse(out.text)
    except InputError:  # e.g. 'cfm-km-pl' and 'cfm-km-pl@cfm-km-pl-cpu-s1' are the same item
        raise InputError(f"--traffic {text!r}: names one checkpoint twice (canonical: {out.text!r})"
                         ) from None
    return out


def validate_traffic(text: str) -> str:
    """`parse_traffic(text).text`: the canonical mix text (what `EpisodeKey.traffic` holds)."""
    return parse_traffic(text).text


def check_oracle(spec: ControllerSpec, traffic: TrafficSpec | str) -> None:
    """The oracle predictor needs every other vehicle replayed (it reads their logged future)."""
    from cosim.sim.traffic.base import TrafficMix

    if spec.predictor == "oracle":
        text = str(traffic)
        names = [n for n, s in TrafficMix.parse(text).fractions if s > 0]
        if names != ["replay"]:
            raise InputError(f"--predictor oracle needs --traffic replay (the log's future), got {text!r}")


def validate_protocols(text: str, flag: str = "--protocol", many: bool = False) -> list[str]:
    """`--protocol`: one of `cosim.runtime.protocols.PROTOCOLS` (strict, ppuu, v), or with `many` a comma list
    of them (table1, evaluate: run each).  -> the names."""
    from cosim.runtime.protocols import parse_protocols

    names = parse_protocols(text, flag)
    if len(names) > 1 and not many:
        raise InputError(f"{flag} {text!r}: one protocol here (expected one of strict, ppuu, v)")
    return names


def check_max_steps(value: int | None, protocols: list[str], flag: str = "--max-steps"
                    ) -> dict[str, int | None]:
    """The step cap per protocol: `value` where given (>= 1), else the protocol's own
    (`cosim.runtime.protocols.default_max_steps`: 1500 for strict, none for ppuu and v)."""
    from cosim.runtime.protocols import default_max_steps

    if value is not None:
        check_count(flag, value)
    return {p: value if value is not None else default_max_steps(p) for p in protocols}


def validate_sumo(text: str) -> str:
    from cosim.sim.sumo import SumoConfig, parse_sumo_overrides

    parse_sumo_overrides(text, SumoConfig())
    return text


def check_count(flag: str, value: int, minimum: int = 1) -> int:
    if value < minimum:
        raise InputError(f"{flag} {value}: must be >= {minimum}")
    return value


RAY_INSTALL = 'pip install -c constraints.txt -e ".[ray]" (a checkout) or pip install "ray>=2.9"'
"""How to get Ray: the project's `ray` extra (pyproject.toml), or Ray itself."""


def check_gui(gui: bool) -> None:
    """`--gui` needs a display to open sumo-gui on: $DISPLAY or $WAYLAND_DISPLAY set (without one the
    episode would fail as 'TraCI server already finished')."""
    if gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InputError("--gui needs a display (no $DISPLAY or $WAYLAND_DISPLAY); use --video")


def check_backend(backend: str | None) -> None:
    """`--backend ray` needs Ray importable (an optional extra)."""
    if backend != "ray":
        return
    try:
        import ray  # noqa: F401  (an import, not find_spec: a broken install fails here too)
    except ImportError as exc:
        raise InputError(f"--backend ray needs Ray ({_one_line(exc)}); install it: {RAY_INSTALL}") from None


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
    """`path` must be a regular file we can append to, or absent, in a directory that accepts a write.

    Refused (InputError, one line): anything that exists and is not a regular file (a directory, a
    device such as /dev/full, whose reads never end; a FIFO, whose open blocks until a reader comes; a
    socket), a dangling symlink or a symlink loop, a parent that is not a writable directory, and a
    directory that takes no bytes (a full disk: a probe file of 64 KiB is written, synced and
    removed, since an empty file is still created on a full disk and permission bits say nothing for
    root or a read-only file system).  Missing parent directories are fine (they are made)."""
    import errno
    import stat

    probe_bytes = 64 * 1024  # some records' worth: a full disk refuses them, an empty file it still makes

    def probe(directory: Path, tolerate: tuple[int, ...] = ()) -> None:
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(dir=directory, prefix=".write-test-")
            with os.fdopen(fd, "wb") as fh:
                fh.write(b"\0" * probe_bytes)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            if exc.errno not in tolerate:
                raise InputError(f"{flag} {path}: cannot write there ({exc.strerror})") from None
        finally:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass

    if path is None:
        return
    p = Path(path)
    try:
        st = os.stat(p)  # follows symlinks: a loop or a dangling link fails here
    except FileNotFoundError:
        st = None
        if p.is_symlink():
            raise InputError(f"{flag} {path}: a dangling symlink (to {os.readlink(p)})") from None
    except OSError as exc:
        why = "a symlink loop" if exc.errno == errno.ELOOP else exc.strerror
        if exc.errno == errno.ENOTDIR:
            up = next((a for a in reversed(p.parents) if a.exists() and not a.is_dir()), p.parent)
            why = f"{up} is not a directory"
        raise InputError(f"{flag} {path}: {why}") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise InputError(f"{flag} {path}: is a directory (expected a JSONL file)")
        if not stat.S_ISREG(st.st_mode):
            kind = ("a character device" if stat.S_ISCHR(st.st_mode) else "a block device"
                    if stat.S_ISBLK(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a socket"
                    if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise InputError(f"{flag} {path}: is {kind} (expected a regular file)")
        try:
            with open(p, "a", encoding="utf-8"):
                pass
        except OSError as exc:
            raise InputError(f"{flag} {path}: cannot append ({exc.strerror})") from None
        # Where the file can be appended to but no file can be made beside it (a directory without
        # write permission), the probe below is not possible; a full disk still shows as ENOSPC.
        probe(p.resolve().parent, tolerate=(errno.EACCES, errno.EPERM))
        return
    parent = p.parent
    while not os.path.lexists(parent):
        parent = parent.parent
    try:
        os.stat(parent)
    except OSError as exc:
        why = "a symlink loop" if exc.errno == errno.ELOOP else "a dangling symlink" \
            if parent.is_symlink() else exc.strerror
        raise InputError(f"{flag} {path}: {parent} is {why}") from None
    if not parent.is_dir():
        raise InputError(f"{flag} {path}: {parent} is not a directory")
    probe(parent)
