"""Episode keys and results: one flat record per episode (DESIGN.md §5), appended to JSONL.

The key's fields are defined once, in `EpisodeKey`; `EpisodeResult` extends the key with the outcome,
so a record carries every key field under the same name and `EpisodeResult.key()` / `key_id()` give the
key back.  A results file is appended and flushed record by record, so a killed batch loses nothing
finished and can resume by skipping keys already present (`completed_ids`).  Lines that are not whole
records (a torn last line after a kill, stray bytes, invalid UTF-8) are skipped, never fatal.
"""

from __future__ import annotations

import json
import os
import subprocess
import warnings
from dataclasses import MISSING, asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path

OUTCOMES = ("success", "collision", "off_road", "timeout", "log_exhausted", "error")

HASH_DIGITS = 16
"""Hex digits of a sha256 kept in `EpisodeKey.data_hash` / `net_hash` (64 bits: identity, not security)."""


@lru_cache(maxsize=1)
def code_version() -> str:
    """`git describe` of the checkout, or the package version outside git."""
    root = Path(__file__).resolve().parents[1]
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"], cwd=root, capture_output=True, text=True, timeout=5
        )
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("i80-cosim")
    except PackageNotFoundError:
        return "unknown"


@dataclass(frozen=True)
class EpisodeKey:
    """What identifies an episode: the same key and seed give the same result, bit for bit.

    This class is the one definition of the key's fields: `id()`, `EpisodeResult` (which extends it)
    and its JSON records all derive from `dataclasses.fields(EpisodeKey)`; a field added here is in
    every record and every id.  A new field needs a default (records written before it existed load
    with the default).

    Data identity: `data_hash` and `net_hash` say which trajectories and which SUMO net the episode ran
    on, so that a resumed batch never reuses a result of other data.  Fill them from the world the
    episode runs in::

        key = EpisodeKey(slot, vid, controller, ..., **world.identity(slot))
        key = dataclasses.replace(key, **world.identity(key.slot))   # or, for a key built earlier

    (`cosim.world.World.identity`; `World.check_key(key)` raises if a key's hashes are not the world's).
    Records written before these fields existed load with '' and never match a key that has them.
    """

    slot: str
    """NGSIM slot name, e.g. '0500-0515'."""
    vehicle_id: int
    """The logged vehicle that becomes the ego."""
    controller: str
    """Controller name (ppuu.controllers registry)."""
    traffic: str = "replay"
    """Traffic mix: 'replay', 'sumo', or shares such as 'replay:0.5,sumo:0.5'."""
    seed: int = 0
    """Seed of SUMO, of the traffic assignment and of any stochastic controller."""
    start_frame: int | None = None
    """First frame (None: the vehicle's first logged frame; a record holds the frame it resolved to)."""
    checkpoint: str = ""
    """Hash of the controller's checkpoint, '' for none."""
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

    def id(self) -> str:
        """The key as one string, every field in declaration order, '/'-separated (resume matches it)."""
        return "/".join(str(getattr(self, f.name)) for f in fields(EpisodeKey))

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
    collision: str
    """'ahead', 'behind', 'side' or '' (our oriented-box test)."""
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
    vehicles: str = ""
    """How many vehicles each traffic provider drove, 'name=count,...' (e.g. 'idm=120,replay=95')."""

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {', '.join(OUTCOMES)}, got {self.outcome!r}")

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
        defaults, unknown ones are ignored."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def key_id(self) -> str:
        """`id()` of this record's key."""
        return self.key().id()


def append_result(path: str | Path, result: EpisodeResult) -> None:
    """Append one record and flush it to disk (after a torn last line from a kill, on a new line)."""
    p = Path(path)
    torn = False
    if p.exists() and p.stat().st_size:
        with open(p, "rb") as fh:
            fh.seek(-1, os.SEEK_END)
            torn = fh.read(1) != b"\n"
    with open(p, "a", encoding="utf-8") as fh:
        fh.write(("\n" if torn else "") + result.to_json() + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def read_results(path: str | Path) -> list[EpisodeResult]:
    """All complete records of a JSONL file.  A line that is not a whole record is skipped: silently
    where it is cut or garbled (not UTF-8, not JSON: what a kill mid-write leaves, also once later
    records follow it), with a warning naming file:line where it is JSON but not a result (a record
    of another format, which would otherwise be rerun without a word)."""
    out = []
    p = Path(path)
    if not p.exists():
        return out
    for i, raw in enumerate(p.read_bytes().split(b"\n")):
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
