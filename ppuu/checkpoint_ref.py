"""One reference type for the checkpoints a run names: which file, and which weights it held.

A checkpoint is named in three places: an ego controller (`--controller cfm-km-pl@REF`, or no REF: the
catalog's shipped default), a traffic item (`--traffic cfm-km-pl@REF`) and a learned predictor
(`--predictor dfm-km@REF`).  REF is a shipped name (a stem in the kind's asset directory, e.g.
'cfm-km-pl-cpu-s2', `shipped`) or a path (with or without its suffix), optionally followed by '#HASH',
the weights the name was made with.  `resolve` turns any of these into a `CheckpointRef`: the file, the
name a record writes (`ref`: the shipped stem for a file in the asset directory, else the path as given)
and the sha256 of the weights file.

**One hash convention.**  The identity of a checkpoint is the sha256 of its weights file (for a ppuu
checkpoint that is also the JSON's ``weights_sha256``, which loading checks).  An episode key's
`checkpoint` field holds its first KEY_DIGITS hex digits; a name ('REF#HASH' in a traffic mix or a
predictor) its first NAME_DIGITS.  The two lengths are one hash cut at two places: both are what the
committed records already hold (16 digits in `checkpoint`, 12 in names), and a record's key id must not
change, so the shorter is a prefix of the longer (a traffic name's hash is the start of the same
checkpoint's key hash) rather than a second convention.

Kinds: 'policy' and 'forward-model' (ppuu checkpoints, NAME.safetensors + NAME.json: a REF names the
pair and the weights file is hashed) and 'file' (a plugin's checkpoint, any format: the file as given is
hashed, never read otherwise here).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

KEY_DIGITS = 16
"""Hex digits of the weights' sha256 in `EpisodeKey.checkpoint` (64 bits: identity, not security)."""
NAME_DIGITS = 12
"""Hex digits of the weights' sha256 in a name 'REF#HASH' (a traffic item, a learned predictor); a prefix
of the key's KEY_DIGITS."""

KINDS = ("policy", "forward-model", "file")



class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message is one line naming the file."""


def paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """(weights, json) paths of a checkpoint given either file or the common stem."""
    p = Path(path)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def sha256_file(path: str | os.PathLike) -> str:
    """sha256 (hex) of a file's bytes, read in 1 MiB blocks (checkpoints, recordings, datasets, nets)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_ASSETS = Path(__file__).resolve().parent / "assets"
ASSET_DIRS = {"policy": _ASSETS / "policy", "forward-model": _ASSETS / "forward"}
"""Where the shipped checkpoints of each kind live (package data; `ppuu.models.policy.ASSETS` and
`ppuu.models.ASSETS` are the same directories)."""


def shipped(kind: str, method: str, seed: int | None = None) -> str:
    """The name of a shipped checkpoint: a policy 'METHOD-cpu-sSEED' (seed >= 1), a forward model
    'VARIANT-cpu' (no seed: one shipped model per variant).  Only the name; `shipped_path` finds it."""
    if kind == "policy":
        if seed is None or int(seed) < 1:
            raise ValueError(f"shipped policy {method}: a seed >= 1 (got {seed!r})")
        return f"{method}-cpu-s{int(seed)}"
    if kind == "forward-model":
        if seed is not None:
            raise ValueError(f"shipped forward model {method}: no seed (got {seed!r})")
        return f"{method}-cpu"
    raise ValueError(f"no shipped checkpoints of kind {kind!r} (kinds: policy, forward-model)")


def shipped_seed(name: str) -> tuple[str, int] | None:
    """A shipped policy's name back to (method, seed): 'cfm-km-pl-cpu-s2' -> ('cfm-km-pl', 2); None for a
    name `shipped('policy', ...)` does not make."""
    method, sep, seed = name.rpartition("-cpu-s")
    if not sep or not method or not seed.isdigit() or int(seed) < 1 or shipped("policy", method,
                                                                                 int(seed)) != name:
        return None
    return method, int(seed)


def shipped_path(kind: str, name: str) -> Path:
    """The weights file of shipped checkpoint `name` of `kind`; `CheckpointError` naming what is shipped
    if there is none."""
    wpath, _ = paths(ASSET_DIRS[kind] / name)
    if not wpath.exists():
        have = sorted(p.stem for p in ASSET_DIRS[kind].glob("*.safetensors"))
        raise CheckpointError(f"no shipped {kind.replace('-', ' ')} {name!r} in {ASSET_DIRS[kind]}; "
                              f"available: {', '.join(have) or 'none'}")
    return wpath


def parse(text: str) -> tuple[str, str]:
    """'REF#HASH' -> (REF, HASH), 'REF' -> (REF, ''), whitespace stripped."""
    ref, _, digest = str(text).partition("#")
    return ref.strip(), digest.strip()


def locate(kind: str, ref: str, label: str = "") -> Path:
    """The file a REF (no '#HASH') names: an existing path (for a ppuu kind, either file of the pair or
    their stem: the weights file), else for a ppuu kind a shipped name.  `CheckpointError` otherwise
    (its message starts with `label`, default the REF)."""
    label = label or ref
    if kind not in KINDS:
        raise ValueError(f"checkpoint kind {kind!r} not one of {', '.join(KINDS)}")
    if not ref:
        raise CheckpointError(f"a {kind} checkpoint: empty reference")
    if kind == "file":
        if not Path(ref).is_file():
            raise CheckpointError(f"{label}: checkpoint {ref!r} is not a file")
        return Path(ref)
    wpath, jpath = paths(ref)
    if wpath.exists() or jpath.exists():
        return wpath
    if "/" in ref or "\\" in ref:
        raise CheckpointError(f"{label}: no checkpoint at {wpath}")
    return shipped_path(kind, ref)


def weights_sha256(path: str | os.PathLike) -> str:
    """sha256 (64 hex digits) of the file `path`.  Read every time, not cached by the file's stat: a
    checkpoint rewritten in place within one mtime tick (same size, same inode) must not keep its old
    identity, and hashing a checkpoint (1-4 MB) costs milliseconds beside an episode."""
    return sha256_file(path)


@dataclass(frozen=True)
class CheckpointRef:
    """A resolved checkpoint: its file and the weights it held when resolved."""

    kind: str
    """One of KINDS."""
    ref: str
    """The name a record writes: the shipped stem for a file in the kind's asset directory, else the
    reference as given (a path)."""
    path: Path
    """The weights file (a plugin's: the file as given)."""
    sha256: str
    """sha256 of the weights file (64 hex digits)."""

    @property
    def key_hash(self) -> str:
        """What `EpisodeKey.checkpoint` holds: the first KEY_DIGITS hex digits."""
        return self.sha256[:KEY_DIGITS]

    @property
    def name_hash(self) -> str:
        """What a name's '#HASH' holds: the first NAME_DIGITS hex digits."""
        return self.sha256[:NAME_DIGITS]

    @property
    def canonical(self) -> str:
        """'REF#HASH' (NAME_DIGITS digits): the reference as a traffic item or a predictor names it."""
        return f"{self.ref}#{self.name_hash}"

    def verify(self) -> Path:
        """The path, after checking that the file still holds these weights (a worker loads the file the
        key was made for, or fails: a retrained file between validation and the episode is not run
        under the old weights' key).  `CheckpointError` naming both hashes otherwise."""
        try:
            now = weights_sha256(self.path)
        except OSError as exc:
            raise CheckpointError(f"{self.path}: cannot read ({exc.strerror or exc})") from None
        if now != self.sha256:
            raise CheckpointError(f"{self.path}: the checkpoint's weights are {now[:NAME_DIGITS]}, not "
                                  f"{self.name_hash} (it was retrained or replaced since the key was made)")
        return self.path


def resolve(kind: str, text: str, default: str = "", label: str = "") -> CheckpointRef:
    """The `CheckpointRef` of 'REF[#HASH]' ('' or '#HASH' alone: `default`, a shipped name or a path).
    A given HASH (any prefix length, e.g. a name's NAME_DIGITS or a key's KEY_DIGITS) must match the
    weights: `CheckpointError` naming both otherwise (messages start with `label`, default `text`)."""
    label = label or str(text)
    ref, digest = parse(text)
    ref = ref or default
    path = locate(kind, ref, label)
    try:
        sha = weights_sha256(path)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if digest and not sha.startswith(digest):
        raise CheckpointError(f"{label}: the checkpoint's weights are {sha[:max(len(digest), NAME_DIGITS)]}, "
                              f"not {digest} (it was retrained or replaced)")
    if kind in ASSET_DIRS and path.resolve().parent == ASSET_DIRS[kind].resolve():
        ref = path.with_suffix("").name  # a shipped file has one name, however it was given
    return CheckpointRef(kind, ref, path, sha)
