"""Recording files: writing one (`write_recording`: NGSIM text plus its JSON provenance sidecar), checking
a file against its sidecar's sha256 (`verified_sha256`), and checking an output directory before any
simulation (`check_output_dir`).
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

from cosim.errors import InputError
from cosim.ngsim import write_ngsim
from cosim.record.recorder import Recording
from ppuu.checkpoints import sha256_file


@functools.lru_cache(maxsize=64)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    del size, mtime_ns  # part of the cache key only: a changed file is hashed again
    return sha256_file(Path(path))


def file_sha256(path: str | Path) -> str:
    """sha256 (hex) of a file's bytes, computed once per process per (path, size, mtime)."""
    p = Path(path).resolve()
    st = p.stat()
    return _sha256_cached(str(p), st.st_size, st.st_mtime_ns)


def sidecar_of(txt: str | Path) -> Path:
    """The provenance sidecar written beside a recording: <stem>.json for <stem>.txt."""
    txt = Path(txt)
    stem = txt.name[: -len(".txt")] if txt.name.endswith(".txt") else txt.name
    return txt.with_name(stem + ".json")


def verified_sha256(txt: str | Path) -> str:
    """sha256 of a trajectories file, checked against the `trajectories_sha256` of its sidecar where it
    has one (a recording; real NGSIM files have none).  Raises `SidecarMismatch` (an InputError) when the
    file is not the one its sidecar describes: truncated, cut short by a full disk, or edited."""
    txt = Path(txt)
    digest = file_sha256(txt)
    sidecar = sidecar_of(txt)
    if not sidecar.is_file():
        return digest
    try:
        expected = json.loads(sidecar.read_text(encoding="utf-8")).get("trajectories_sha256")
    except (OSError, UnicodeDecodeError, ValueError, AttributeError) as exc:
        raise SidecarMismatch(f"{sidecar}: unreadable sidecar of {txt.name} ({type(exc).__name__}); "
                              "re-record the slot or delete the sidecar") from None
    if expected is not None and expected != digest:
        raise SidecarMismatch(
            f"{txt}: does not match the sha256 in its sidecar {sidecar.name} (truncated or edited?): "
            f"re-record it (make_dataset.py record) or, for a deliberate edit, delete the sidecar")
    return digest


class SidecarMismatch(InputError):
    """A recording whose bytes are not those its sidecar's sha256 describes."""


def slot_file_names(slot: str) -> tuple[str, str]:
    """(trajectories file, sidecar) names of a slot, NGSIM style."""
    return f"trajectories-{slot}.txt", f"trajectories-{slot}.json"


def write_recording(rec: Recording, out_dir: str | Path, stem: str | None = None) -> tuple[Path, Path]:
    """Write rec as out_dir/<stem>.txt (NGSIM format) and out_dir/<stem>.json (provenance), both
    atomically.  stem defaults to "trajectories-<slot>"."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = stem or f"trajectories-{rec.meta['slot']}"
    txt, sidecar = out_dir / f"{stem}.txt", out_dir / f"{stem}.json"
    write_ngsim(txt, rec.rows)
    meta = dict(rec.meta, trajectories_sha256=sha256_file(txt))
    fd, tmp = tempfile.mkstemp(prefix=sidecar.name + ".", suffix=".tmp", dir=out_dir)
    with os.fdopen(fd, "w") as f:
        json.dump(meta, f, indent=2, sort_keys=True)
        f.write("\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, sidecar)
    return txt, sidecar


def check_output_dir(out_dir: str | Path, names: Sequence[str], overwrite: bool = False) -> Path:
    """Check, before any simulation, that `names` can be written into `out_dir`: it is (or can be made) a
    directory, a file can be created in it, and none of `names` exists unless `overwrite`.  Raises
    `InputError` with one line naming the path otherwise; returns the directory (created if missing)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --out must be a directory, this is a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"{out}: cannot write here ({exc.strerror or exc})") from None
    if not overwrite:
        for name in names:
            if (out / name).exists():
                raise InputError(f"{out / name}: exists; pass --force to overwrite it, or another --out")
    return out
