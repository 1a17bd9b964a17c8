"""The one checkpoint reference type (`ppuu.checkpoint_ref`): parse, resolve, canonicalise, shipped names,
one hash convention."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from ppuu import checkpoint_ref as cr
from ppuu.checkpoint_ref import CheckpointError

ROOT = Path(__file__).resolve().parents[2]
POLICIES = cr.ASSET_DIRS["policy"]


def _copy(stem: str, dst: Path) -> Path:
    for suffix in (".safetensors", ".json"):
        shutil.copyfile(POLICIES / f"{stem}{suffix}", dst.with_name(dst.name + suffix))
    return dst.with_name(dst.name + ".safetensors")


def test_shipped_names_and_back():
    assert cr.shipped("policy", "cfm-km-pl", 2) == "cfm-km-pl-cpu-s2"
    assert cr.shipped("forward-model", "dfm-km") == "dfm-km-cpu"
    assert cr.shipped_seed("dfm-km-pl-logged-cpu-s3") == ("dfm-km-pl-logged", 3)
    for name in ("check-batch", "cfm-km-pl-cpu-s0", "cfm-km-pl-cpu-s01", "-cpu-s1", "cfm-km-pl-cpu-sx"):
        assert cr.shipped_seed(name) is None, name
    with pytest.raises(ValueError):
        cr.shipped("policy", "cfm-km-pl", 0)
    with pytest.raises(ValueError):
        cr.shipped("forward-model", "dfm-km", 1)
    assert cr.shipped_path("policy", "cfm-pl-cpu-s1") == POLICIES / "cfm-pl-cpu-s1.safetensors"
    with pytest.raises(CheckpointError, match="no shipped policy 'cfm-pl-cpu-s9'.*available: .*cfm-pl-cpu"):
        cr.shipped_path("policy", "cfm-pl-cpu-s9")


def test_parse():
    assert cr.parse(" a/b.safetensors # ab12 ") == ("a/b.safetensors", "ab12")
    assert cr.parse("cfm-km-pl-cpu-s1") == ("cfm-km-pl-cpu-s1", "")
    assert cr.parse("") == ("", "")


def test_every_spelling_of_a_shipped_file_is_one_reference():
    want = hashlib.sha256((POLICIES / "cfm-km-pl-cpu-s2.safetensors").read_bytes()).hexdigest()
    refs = {cr.resolve("policy", text) for text in (
        "cfm-km-pl-cpu-s2", f"{POLICIES}/cfm-km-pl-cpu-s2", f"{POLICIES}/cfm-km-pl-cpu-s2.json",
        f"{POLICIES}/cfm-km-pl-cpu-s2.safetensors", f"cfm-km-pl-cpu-s2#{want[:12]}",
        f"cfm-km-pl-cpu-s2#{want[:16]}")} | {cr.resolve("policy", "", default="cfm-km-pl-cpu-s2")}
    assert len(refs) == 1
    (ref,) = refs
    assert ref.ref == "cfm-km-pl-cpu-s2" and ref.sha256 == want
    assert ref.path.resolve() == (POLICIES / "cfm-km-pl-cpu-s2.safetensors").resolve()
    # One hash cut at two lengths: the key's 16 digits start with the name's 12.
    assert ref.key_hash == want[:cr.KEY_DIGITS] and ref.name_hash == want[:cr.NAME_DIGITS]
    assert ref.key_hash.startswith(ref.name_hash) and ref.canonical == f"cfm-km-pl-cpu-s2#{want[:12]}"
    # The JSON's weights_sha256 is the same hash (loading checks it).
    assert json.loads((POLICIES / "cfm-km-pl-cpu-s2.json").read_text())["weights_sha256"] == want


def test_the_committed_records_hold_this_convention():
    """A table1 record of the seed-1 CFM-KM PL ego in its own traffic: the key's checkpoint and the
    traffic name's hash are the two cuts of the one hash of the shipped file.  (The warped-log CFM-KM PL,
    another checkpoint of the method, drove as ego in that traffic too: its records name its own hash.)"""
    ref = cr.resolve("policy", "cfm-km-pl-cpu-s1")
    warped = cr.resolve("policy", "cfm-km-pl-warped-cpu-s1")
    traffic = f"cfm-km-pl@{ref.canonical}"
    with open(ROOT / "docs" / "data" / "table1" / "records.jsonl") as fh:
        rows = [json.loads(line) for line in fh if line.strip()]
    hits = [r for r in rows if r["controller"] == "cfm-km-pl" and r["traffic"] == traffic]
    assert hits and {r["checkpoint"] for r in hits} == {ref.key_hash, warped.key_hash}


def test_a_path_keeps_its_spelling_and_a_stale_hash_is_refused(tmp_path):
    path = _copy("cfm-pl-cpu-s1", tmp_path / "mine")
    ref = cr.resolve("policy", str(tmp_path / "mine"))
    assert ref.ref == str(tmp_path / "mine") and ref.path == path
    assert cr.resolve("policy", str(path)).sha256 == ref.sha256
    with pytest.raises(CheckpointError, match="retrained or replaced"):
        cr.resolve("policy", f"{tmp_path / 'mine'}#000000000000")
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        cr.resolve("policy", str(tmp_path / "absent"))
    with pytest.raises(CheckpointError, match="no shipped policy"):
        cr.resolve("policy", "no-such-name")


def test_verify_sees_weights_rewritten_in_place(tmp_path):
    """Same path, same size, same inode, possibly the same mtime tick: still another identity."""
    path = _copy("cfm-km-pl-cpu-s1", tmp_path / "ckpt")
    ref = cr.resolve("policy", str(path))
    assert ref.verify() == path
    with open(path, "r+b") as fh:
        fh.write((POLICIES / "cfm-km-pl-cpu-s3.safetensors").read_bytes())
    assert path.stat().st_size == (POLICIES / "cfm-km-pl-cpu-s1.safetensors").stat().st_size
    with pytest.raises(CheckpointError, match="retrained or replaced"):
        ref.verify()
    assert cr.resolve("policy", str(path)).sha256 != ref.sha256


def test_a_plugin_file_is_hashed_as_given(tmp_path):
    path = tmp_path / "weights.pt"
    path.write_bytes(b"any format at all")
    ref = cr.resolve("file", str(path))
    assert ref.path == path and ref.ref == str(path)
    assert ref.sha256 == hashlib.sha256(b"any format at all").hexdigest()
    with pytest.raises(CheckpointError, match="is not a file"):
        cr.resolve("file", str(tmp_path))
