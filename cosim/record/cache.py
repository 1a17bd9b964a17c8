"""The recordings cache: `default_slot_path` records a slot once into `cache_dir()` under a name that
carries a hash of everything that decides its bytes (`_recording_key`), and reuses it after.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import logging
import os
import sys
import warnings
from pathlib import Path

from cosim.errors import InputError
from cosim.record.demand import SlotSpec, slot_spec
from cosim.record.files import SidecarMismatch, sidecar_of, verified_sha256, write_recording
from cosim.record.recorder import DEFAULT_SEED, record
from cosim.sim.network import DEFAULT_NET
from ppuu.checkpoints import sha256_file

logger = logging.getLogger("cosim.record")
"""The logger of the first-use announcement: named after the package, as it was when this was one module."""

DEFAULT_MINUTES = 2.0
"""Length of the bundled short recording [min]."""
CACHE_ENV = "I80_COSIM_CACHE"
"""Environment variable overriding the cache directory of `default_slot_path`."""


def cache_dir() -> Path:
    """Where `default_slot_path` keeps recordings (and the split cache): $I80_COSIM_CACHE or
    ~/.cache/i80-cosim, created on first use (a fresh machine has neither)."""
    env = os.environ.get(CACHE_ENV)
    path = Path(env) if env else Path.home() / ".cache" / "i80-cosim"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{path}: cache directory not writable ({exc.strerror or exc}); set "
                         f"{CACHE_ENV} to a writable directory") from None
    return path


_KEYED_PACKAGES = ("record", "ngsim")
"""The packages of `cosim` whose code is in `_recording_key`: this one (demand, recorder, files) and
`cosim.ngsim` (the writer's formatting decides the bytes too)."""
_KEYED_MODULES = ("sim/drivers.py",)
"""Further modules of `cosim` in the key: the drivers' settings (`VehicleMix`, `LateralSpeedLimiter`)."""


def _keyed_sources() -> list[Path]:
    """The source files of `_KEYED_PACKAGES` (package by package, then by file name), then
    `_KEYED_MODULES`, in a fixed order."""
    root = Path(__file__).resolve().parent.parent
    packages = [p for pkg in _KEYED_PACKAGES for p in sorted((root / pkg).glob("*.py"))
                if not p.name.startswith(".")]  # not an editor's lock or temp file
    return packages + [root / m for m in _KEYED_MODULES]


def _recording_key(spec: SlotSpec, minutes: float, seed: int, net_file: Path) -> str:
    """Hash of everything that determines a recording's bytes: spec, duration, seed, net, the code of
    `_KEYED_PACKAGES` (`_keyed_sources`, concatenated) and SUMO's version."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        sumo_version = version("libsumo")
    except PackageNotFoundError:  # pragma: no cover - libsumo is a dependency
        sumo_version = "unknown"
    h = hashlib.sha256()
    h.update(json.dumps(dataclasses.asdict(spec), sort_keys=True).encode())
    h.update(f"{minutes!r}|{seed}".encode())
    h.update(sha256_file(net_file).encode())
    for src in _keyed_sources():
        h.update(src.read_bytes())
    h.update(sumo_version.encode())
    return h.hexdigest()[:12]


def default_slot_path(slot: str = "0500-0515", minutes: float = DEFAULT_MINUTES,
                      seed: int = DEFAULT_SEED, net_file: str | Path = DEFAULT_NET,
                      progress: bool | None = None) -> Path:
    """Path of a recorded slot file that exists, recording it into `cache_dir()` on first use.

    The file name carries a hash of what determines its content, so a change of the code, the net or
    SUMO records a fresh file instead of reusing a stale one.  A cached file that does not match its
    sidecar's sha256 (cut short, edited) is recorded again.  Concurrent callers (a process pool) wait on
    a lock instead of recording twice.  The default 2-minute slot takes about 20-40 s once.  A cache
    directory that cannot be written raises `InputError` (one line naming it and $I80_COSIM_CACHE).
    A recording is announced on this module's logger (INFO; the command line shows it) and shows a
    tqdm bar on stderr when `progress` is True, or None (the default) and stderr is a terminal.
    """
    spec = slot_spec(slot)
    net_file = Path(net_file)
    key = _recording_key(spec, minutes, seed, net_file)
    out_dir = cache_dir()
    stem = f"trajectories-{slot}-{minutes:g}min-seed{seed}-{key}"
    path = out_dir / f"{stem}.txt"
    if _cached_recording_ok(path):
        return path
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        lock = open(out_dir / f"{stem}.lock", "w")  # held across the recording below
    except OSError as exc:
        raise InputError(f"{out_dir}: cache directory not writable ({exc.strerror or exc}); set "
                         f"{CACHE_ENV} to a writable directory") from None
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not _cached_recording_ok(path, warn=False):  # another process may have recorded it
                logger.info("recording slot %s (%g min after a %g s warm-up, seed %d) into %s, once",
                            slot, minutes, spec.warmup_s, seed, out_dir)
                show = _stderr_is_terminal() if progress is None else progress
                rec = record(spec, minutes=minutes, seed=seed, net_file=net_file, progress=show)
                try:
                    write_recording(rec, out_dir, stem=stem)
                except OSError as exc:
                    raise InputError(f"{out_dir}: cannot write the recording ({exc.strerror or exc}); set "
                                     f"{CACHE_ENV} to a writable directory") from None
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    verified_sha256(path)
    return path


def _stderr_is_terminal() -> bool:
    try:
        return sys.stderr is not None and sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced or closed stderr
        return False


def _cached_recording_ok(path: Path, warn: bool = True) -> bool:
    """Whether a cached recording and its sidecar exist and agree (warns when they do not)."""
    if not (path.is_file() and sidecar_of(path).is_file()):
        return False
    try:
        verified_sha256(path)
    except SidecarMismatch as exc:
        if warn:
            warnings.warn(f"{exc}; recording it again", stacklevel=3)
        return False
    return True
