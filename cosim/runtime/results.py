"""Episode keys and results: one flat record per episode (DESIGN.md §5), appended to JSONL.

The key's fields are defined once, in `EpisodeKey`; `EpisodeResult` extends the key with the outcome,
so a record carries every key field under the same name and `EpisodeResult.key()` / `key_id()` give the
key back.  A results file is appended and flushed record by record, so a killed batch loses nothing
finished and can resume by skipping keys already present (`completed_ids`).  Lines that are not whole
records (a torn last line after a kill, stray bytes, invalid UTF-8) are skipped, never fatal.  A results
file is only ever a regular file: reading or appending to anything else (a device whose reads never end,
a FIFO whose open blocks) is refused.  A batch holds `results_lock` on the file while it runs, so a second
batch on the same file waits and then resumes instead of running every episode twice.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import stat
import tempfile
import warnings
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import MISSING, asdict, dataclass, fields, replace
from pathlib import Path

from cosim.errors import InputError
from cosim.version import code_version
from ppuu.units import DT

logger = logging.getLogger(__name__)

OUTCOMES = ("success", "collision", "off_road", "timeout", "log_exhausted", "error")

HASH_DIGITS = 16
"""Hex digits of a sha256 kept in `EpisodeKey.data_hash` / `net_hash` (64 bits: identity, not security)."""


@dataclass(frozen=True)
class EpisodeKey:
    """What identifies an episode: the same key and seed give the same result, bit for bit.

    This class is the one definition of the key's fields: `id()`, `EpisodeResult` (which extends it)
    and its JSON records all derive from `dataclasses.fields(EpisodeKey)`; a field added here is in
    every record and every id.  A new field needs a default (records written before it existed load
    with the default).

    A key is made from validated specs and the world by `cosim.runtime.keys.episode_key`, the one place every
    front end makes one (so each field means the same wherever a key comes from).

    Data identity: `data_hash` and `net_hash` say which trajectories and which SUMO net the episode ran
    on, so that a resumed batch never reuses a result of other data.  `episode_key` fills them from the
    world the episode runs in (`cosim.runtime.world.World.identity`); for a key built earlier::

        key = dataclasses.replace(key, **world.identity(key.slot))

    (`World.check_key(key)` raises if a key's hashes are not the world's).
    Records written before these fields existed load with '' and never match a key that has them.
    """

    slot: str
    """NGSIM slot name, e.g. '0500-0515'."""
    vehicle_id: int
    """The logged vehicle that becomes the ego."""
    controller: str
    """Controller name (ppuu.control.catalog)."""
    traffic: str = "replay"
    """Traffic mix: 'replay', 'sumo', or shares such as 'replay:0.5,sumo:0.5'."""
    seed: int = 0
    """Seed of SUMO, of the traffic assignment and of any stochastic controller."""
    start_frame: int | None = None
    """First frame (None: the vehicle's first logged frame; a record holds the frame it resolved to)."""
    checkpoint: str = ""
    """The weights the controller loads: the first 16 hex digits of the sha256 of its weights file
    (`ppuu.checkpoint_ref.CheckpointRef.key_hash`; of the shipped default for a controller given without
    a path), '' for a controller without a checkpoint.  A traffic or predictor name's '#HASH' is the first
    12 of the same hash."""
    predictor: str = ""
    """Environment predictor of a planner ('constant-velocity', 'oracle', ...)."""
    options: str = ""
    """Controller overrides as 'name=value,...' (e.g. 'offroad_weight=28.8,warm_start=true'), '' for none."""
    sumo: str = ""
    """SUMO overrides as 'name=value,...' over `SumoConfig` fields (e.g. 'sublane_resolution=0.8')."""
    data_hash: str = ""
    """First HASH_DIGITS hex digits of the sha256 of the slot's trajectories file (`World.slot_sha256`);
    '' = not recorded (records older than this field)."""
    net_hash: str = ""
    """First HASH_DIGITS hex digits of the sha256 of the SUMO net file (`World.net_sha256`); '' = not
    recorded."""
    max_steps: int | None = None
    """Step cap of the episode (`EpisodeConfig.max_steps`: a timeout after this many controlled steps);
    `cosim.eval.evaluate.Task` fills it from its config.  None = not recorded: a record written before this
    field existed reads as its cap where the record shows it (a timeout stops at the cap: max_steps =
    steps), else None, and `with_caps` lets it stand for a key whose cap it ended within.  Under the
    reference protocols ('ppuu', 'v') None is their rule: no cap, the log's end only."""
    protocol: str = "strict"
    """Evaluation protocol (`cosim.runtime.protocols`): 'strict' (ours), 'ppuu' (the PPUU evaluator's), 'v'
    (the paper author's newer evaluator's).  Records written before this field are 'strict'."""

    def id(self) -> str:
        """The key as one string, every field in declaration order, '/'-separated (resume matches it).
        The protocol, the last field, is left out where it is the default 'strict', so the ids of every
        record written before it existed stay what they were; any other protocol adds one more part (an
        id of 'ppuu' or 'v' has one part more than a strict one and never equals it)."""
        parts = [str(getattr(self, f.name)) for f in fields(EpisodeKey)]
        if self.protocol == "strict":
            parts.pop()
        return "/".join(parts)

    def key(self) -> EpisodeKey:
        """The key alone (for an `EpisodeResult`, its key fields)."""
        return EpisodeKey(**{f.name: getattr(self, f.name) for f in fields(EpisodeKey)})


KEY_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(EpisodeKey))
"""Names of the key's fields, in order."""

_ZERO = {"bool": False, "str": "", "int": 0, "float": 0.0}


@dataclass(frozen=True, kw_only=True)
class EpisodeResult(EpisodeKey):
    """The outcome and measurements of one episode (flat, JSON-serialisable): the key's fields (inherited
    from `EpisodeKey`, start_frame resolved) followed by these.  Build one with `from_key`."""

    code_version: str
    """`code_version()` of the checkout that ran the episode."""
    outcome: str
    """One of OUTCOMES."""
    success: bool
    """The protocol's success (under 'v': arrived with no pixel collision, V's success_rate)."""
    collision: str
    """'ahead', 'behind', 'side' or '' (where the first counted collision was, from the other car's centre
    in the ego's frame; the protocol decides what counts, `cosim.runtime.protocols`)."""
    collision_with: str
    """SUMO id of the vehicle hit, '' for none."""
    off_road: bool
    steps: int
    """Controlled steps (after the context)."""
    time_s: float
    """Controlled time [s]."""
    distance_m: float
    """Distance the ego's front advanced along x while controlled [m]."""
    mean_speed: float
    """[m/s] over the controlled steps."""
    cost_proximity: float
    """Mean per-step PPUU proximity cost."""
    cost_lane: float
    cost_offroad: float
    ms_per_step: float
    """Wall time per controlled step: simulation, rendering, tests and controller [ms]."""
    ms_controller: float
    """Of which the controller [ms]."""
    sumo_collisions: int
    """Steps in which SUMO's own list reported the ego colliding (cross-check)."""
    final_x: float
    """x of the ego's front at the end [m]."""
    error: str = ""
    """The error of a failed episode ('' otherwise)."""
    traffic_collisions: int = 0
    """Crashes of controller-driven traffic (with each other or with other traffic): the agents involved
    were removed and the episode went on (only the ego's outcome ends it)."""
    traffic_off_road: int = 0
    """Controller-driven traffic vehicles that left the road (removed)."""
    traffic_agent_steps: int = 0
    """Controller-driven traffic vehicles acting, summed over the episode's steps (x 0.1 s: the traffic's
    vehicle time, the denominator of its crash rate per vehicle-minute); 0 in a record written before
    the field."""
    vehicles: str = ""
    """How many vehicles each traffic provider drove, 'name=count,...' (e.g. 'idm=120,replay=95')."""
    success_alt: bool | None = None
    """V's success_rate_alt (protocol 'v'): the ego arrived with no *ahead* collision (pixel collisions
    behind or beside allowed).  Where the first collision ends the episode ('strict', 'ppuu') it equals
    `success`; None in a record written before the field (read as `success`, `success_alt_of`)."""

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {', '.join(OUTCOMES)}, got {self.outcome!r}")

    @property
    def traffic_vehicle_minutes(self) -> float:
        """Vehicle time of the controller-driven traffic [min] (0 for records before the field)."""
        return self.traffic_agent_steps * DT / 60.0

    @property
    def success_alt_of(self) -> bool:
        """`success_alt`, or `success` for a record without it."""
        return self.success if self.success_alt is None else bool(self.success_alt)

    @classmethod
    def from_key(cls, key: EpisodeKey, *, start_frame: int | None = None, **outcome) -> EpisodeResult:
        """The record of an episode of `key`: the key's fields, this checkout's `code_version()` and the
        given outcome fields (all the fields of `EpisodeResult` after the key's; those without a default
        must be given).  start_frame: the frame the episode resolved a key's start_frame None to (must
        agree with an explicit one)."""
        clash = sorted(set(outcome) & {*KEY_FIELDS, "code_version"})
        if clash:
            raise TypeError(f"from_key takes the key's fields from the key, not as arguments: {clash}")
        values = {name: getattr(key, name) for name in KEY_FIELDS}
        if start_frame is not None:
            if key.start_frame is not None and int(key.start_frame) != int(start_frame):
                raise ValueError(f"start_frame {start_frame} contradicts the key's {key.start_frame}")
            values["start_frame"] = int(start_frame)
        return cls(**values, code_version=code_version(), **outcome)

    @classmethod
    def failed(cls, key: EpisodeKey, error: str) -> EpisodeResult:
        """The record of an episode that could not even start (bad key, missing data, ...): zeros."""
        zeros = {f.name: _ZERO[str(f.type)] for f in fields(cls) if f.name not in KEY_FIELDS
                 and f.name != "code_version" and f.default is MISSING and f.default_factory is MISSING}
        zeros.update(outcome="error", error=error)
        return cls.from_key(key, start_frame=0 if key.start_frame is None else None, **zeros)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> EpisodeResult:
        """A record from its JSON object; fields it lacks (written before they existed) get their
        defaults, unknown ones are ignored.  A record without max_steps that timed out ran with a cap of
        its steps (the only step count at which an episode times out)."""
        names = {f.name for f in fields(cls)}
        values = {k: v for k, v in d.items() if k in names}
        if "max_steps" not in d and d.get("outcome") == "timeout" and isinstance(d.get("steps"), int):
            values["max_steps"] = d["steps"]
        return cls(**values)

    def key_id(self) -> str:
        """`id()` of this record's key."""
        return self.key().id()


def fits(record: EpisodeResult, max_steps: int) -> bool:
    """Whether `record` is the result an episode of its key gives under a cap of `max_steps` steps: it
    timed out exactly there, or it ended otherwise within them (the cap only decides when an episode
    times out, so an episode that ended earlier ends the same under any cap it did not reach)."""
    if record.outcome == "timeout":
        return record.steps == max_steps
    return record.steps <= max_steps


def with_caps(records: Mapping[str, EpisodeResult], keys: Iterable[EpisodeKey]) -> dict[str, EpisodeResult]:
    """`records` (by key id) plus, for each of `keys` with a cap and no record of its own, the record
    without a cap (max_steps None: written before the cap was in the key) of its other fields, if it
    `fits` the cap: that record read as one of the cap (`replace(record, max_steps=cap)`), so resume and
    the tables built from old records find it under the key's id."""
    out = dict(records)
    for key in keys:
        if key.max_steps is None or key.id() in out:
            continue
        old = records.get(replace(key.key(), max_steps=None).id())
        if old is not None and fits(old, key.max_steps):
            out[key.id()] = replace(old, max_steps=key.max_steps)
    return out


def _open_regular(path: Path, flags: int) -> int:
    """os.open(path, flags) without blocking (a FIFO opens at once), refused unless a regular file."""
    fd = os.open(path, flags | os.O_NONBLOCK, 0o666)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OSError(errno.EINVAL, "not a regular file (a results file must be one)", str(path))
    return fd


def append_result(path: str | Path, result: EpisodeResult) -> None:
    """Append one record and flush it to disk (after a torn last line from a kill, on a new line).
    OSError if the file cannot take it (also where it is not a regular file)."""
    fd = _open_regular(Path(path), os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    with os.fdopen(fd, "ab") as fh:
        torn = False
        size = os.fstat(fd).st_size
        if size:
            with open(path, "rb") as rd:
                rd.seek(size - 1)
                torn = rd.read(1) != b"\n"
        fh.write((("\n" if torn else "") + result.to_json() + "\n").encode("utf-8"))
        fh.flush()
        os.fsync(fh.fileno())


class ResultsWriteError(RuntimeError):
    """A record could not be appended to its results file (a full disk, ...); the message is one line
    that says where the record was kept instead."""


def save_result(path: str | Path, result: EpisodeResult) -> None:
    """`append_result`, and where that fails, keep the record elsewhere and raise ResultsWriteError: in
    TMPDIR/NAME.unsaved-PID.jsonl (to append to the results file once it takes writes again), or where
    that fails too, in the error's message itself, so a finished episode is never lost without a word."""
    try:
        append_result(path, result)
        return
    except OSError as exc:
        why = exc.strerror or str(exc)
    spare = Path(tempfile.gettempdir()) / f"{Path(path).name}.unsaved-{os.getpid()}.jsonl"
    try:
        append_result(spare, result)
        kept = f"kept in {spare} (append it to {path} and rerun to resume)"
    except OSError:
        kept = f"not kept anywhere else; the record: {result.to_json()}"
    raise ResultsWriteError(f"cannot write the record of {result.key_id()} to {path} ({why}); {kept}")


@contextmanager
def results_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive advisory lock (fcntl.flock) on the results file `path` (made if absent) for the
    block: a second batch on the same file waits here, saying so on stderr, until the first is done, and
    then resumes from its records.  The lock is on the results file itself, not a sidecar, so nothing is
    left beside it and a file in a directory that takes no new files can still be locked; it goes with
    the process, however that ends (kill -9 included)."""
    fd = _open_regular(Path(path), os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            logger.warning("waiting for another run on %s to finish (it holds the file's lock)", path)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def read_results(path: str | Path) -> list[EpisodeResult]:
    """All complete records of a JSONL file.  A line that is not a whole record is skipped: silently
    where it is cut or garbled (not UTF-8, not JSON: what a kill mid-write leaves, also once later
    records follow it), with a warning naming file:line where it is JSON but not a result (a record
    of another format, which would otherwise be rerun without a word).  A missing file has none;
    anything but a regular file is an InputError, never read (a device's reads may never end)."""
    out = []
    p = Path(path)
    if not p.exists():
        return out
    try:
        fd = _open_regular(p, os.O_RDONLY)
    except OSError as exc:
        raise InputError(f"{p}: cannot read it as results ({exc.strerror})") from None
    with os.fdopen(fd, "rb") as fh:
        data = fh.read()
    for i, raw in enumerate(data.split(b"\n")):
        if not raw.strip():
            continue
        try:
            d = json.loads(raw.decode("utf-8"))
        except ValueError:  # UnicodeDecodeError, JSONDecodeError: a torn or garbled line
            continue
        try:
            if not isinstance(d, dict):
                raise TypeError(f"a JSON {type(d).__name__}, not an object")
            out.append(EpisodeResult.from_dict(d))
        except (TypeError, ValueError) as exc:
            warnings.warn(f"{p}:{i + 1}: not a result record, skipped ({exc})", stacklevel=2)
    return out


def completed_ids(path: str | Path) -> set[str]:
    """Key ids of the records in a results file (what a resumed batch skips)."""
    return {r.key_id() for r in read_results(path)}
