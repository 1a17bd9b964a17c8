"""Per-vehicle learning episodes from NGSIM-format slots, as PPUU's simulator dumps them (ppuu.dataset).

The episodes of every vehicle of a slot's log (states, actions by the inverse of the kinematic model, the
valid frames, the states' drift from the log) are `cosim.learn.log_episodes`'s; stored with them:

* per frame the 3-channel raster (lanes, vehicles, off-road) of every other logged vehicle at that frame,
  rendered with ppuu.dataset_render.render_scenes (the batched renderer on the stored boxes, so on-the-fly
  renders equal the stored frames), the PPUU costs of that frame (`ppuu.costs.ppuu_cost` on frames / 255,
  as `World.step_costs`), and once per episode the ego footprint channel and the car size.

Episodes are split 80/10/10 by a seeded permutation, the normaliser comes from the train split, and a
JSON manifest records the sources (sha256), code version, counts, clipping and skips.  Without a data
directory the slots are our SUMO recordings, recorded in full (15 minutes) on first use
(`cosim.record.default_slot_path`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cosim.errors import InputError
from cosim.learn.log_episodes import VALID_X, slot_episodes, state_drift
from cosim.version import code_version
from ppuu import kinematics
from ppuu.batch import Normaliser
from ppuu.checkpoints import sha256_file
from ppuu.dataset import open_dataset
from ppuu.dataset_render import SlotVehicles, ego_image, frame_costs, render_scenes
from ppuu.dataset_store import FORMAT, FORMAT_VERSION, SPLITS

MIN_FRAMES = 20 + 30
"""Default shortest stored episode: 20 context frames + a 30-step horizon (the quality table's)."""


@dataclass(frozen=True)
class BuildConfig:
    """What `build` makes."""

    slots: tuple[str, ...]
    """Slot names, e.g. ("0400-0415", "0500-0515", "0515-0530")."""
    out: Path
    """Output dataset directory (must not hold a dataset unless `overwrite`)."""
    data_dir: Path | None = None
    """Directory of the user's trajectories-<slot>.txt files; None: our recordings."""
    min_frames: int = MIN_FRAMES
    """Episodes with fewer valid frames are skipped (counted)."""
    split_seed: int = 0
    """Seed of the episode permutation behind the 80/10/10 split."""
    split_fractions: tuple[float, float] = (0.8, 0.1)
    """Train and val shares (test gets the rest); counts are floor(share * episodes)."""
    store_frames: bool = False
    """Render and keep every frame and its PPUU costs (frames.npy, costs.npy); False (the default): boxes
    only, nothing rendered at build time (the loader renders each batch, costs included)."""
    record_minutes: float = 15.0
    """Length of the recordings made when data_dir is None [min]."""
    record_seed: int = 1
    """Seed of those recordings."""
    max_vehicles: int | None = None
    """Only the first this many vehicles (by id) of each slot become episodes (quick builds, tests); all
    vehicles are still drawn in the rasters."""
    chunk: int = 2048
    """Frames rendered per renderer call."""
    overwrite: bool = False
    """Replace an existing dataset in `out`."""
    progress: bool = True
    """tqdm progress bar."""


DRIFT_LEVELS = (0.25, 0.5, 1.0, 2.0)
"""Drift thresholds [m] the manifest counts frames and episodes above."""


def drift_summary(drift: np.ndarray, lens: np.ndarray) -> dict:
    """Counts of frames and episodes (by their largest drift) above DRIFT_LEVELS."""
    starts = np.r_[0, np.cumsum(lens)[:-1]]
    ep_max = np.maximum.reduceat(drift, starts) if len(drift) else np.zeros(0)
    return {"max_m": round(float(drift.max()), 3) if len(drift) else 0.0,
            "frames_above": {f"{t:g}": int((drift > t).sum()) for t in DRIFT_LEVELS},
            "episodes_above": {f"{t:g}": int((ep_max > t).sum()) for t in DRIFT_LEVELS}}


def add_drift(root: str | Path) -> dict:
    """Write drift.npy into a dataset built before the builder stored it, from the sources its manifest
    names (their sha256 must match), and add it to the manifest.  -> the drift summary."""
    from cosim.runtime.world import World

    root = Path(root)
    ds = open_dataset(root)
    with tempfile.TemporaryDirectory() as tmp:
        for src in ds.manifest["sources"]:
            path = Path(src["path"])
            if sha256_file(path) != src["sha256"]:
                raise InputError(f"{path}: sha256 differs from the dataset's manifest ({root})")
            (Path(tmp) / f"trajectories-{src['slot']}.txt").symlink_to(path)
        world = World(tmp)
        drift = np.empty(ds.n_frames, dtype=np.float32)
        for e in range(len(ds)):
            s, vid, first, n, off = (int(v) for v in ds.episodes[e])
            track = world.log(ds.slots[s]).track(vid)
            lo = first - int(track.frames[0])
            drift[off:off + n] = state_drift(np.asarray(ds.states[off:off + n]), track.rear[lo:lo + n])
    np.save(root / "drift.npy", drift)
    summary = drift_summary(drift, np.asarray(ds.episodes[:, 3]))
    manifest = dict(ds.manifest)
    manifest["drift"] = dict(summary, added_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                             added_by="cosim.learn.dataset_build.add_drift", code_version=code_version())
    manifest["files"]["drift.npy"] = {"shape": [len(drift)], "dtype": "float32",
                                      "bytes": (root / "drift.npy").stat().st_size}
    tmp_manifest = root / "manifest.json.tmp"
    tmp_manifest.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp_manifest, root / "manifest.json")
    return summary


def split_codes(n: int, seed: int, fractions: tuple[float, float] = (0.8, 0.1)) -> np.ndarray:
    """(n,) int8 split codes (0 train, 1 val, 2 test) of n episodes: a seeded permutation, the first
    floor(f_train n) train, the next floor(f_val n) val, the rest test (PPUU's 80/10/10)."""
    perm = np.random.default_rng(seed).permutation(n)
    n_train, n_val = int(fractions[0] * n), int(fractions[1] * n)
    codes = np.full(n, 2, dtype=np.int8)
    codes[perm[:n_train]] = 0
    codes[perm[n_train:n_train + n_val]] = 1
    return codes


def slot_vehicles(log) -> SlotVehicles:
    """Every vehicle of a LogIndex per frame, as the on-the-fly renderer stores them."""
    tracks = [log.tracks[v] for v in sorted(log.tracks)]
    frames = np.concatenate([t.frames for t in tracks])
    vid = np.concatenate([np.full(len(t), t.vehicle_id, dtype=np.int64) for t in tracks])
    centre = np.concatenate([t.front - 0.5 * t.length * t.heading for t in tracks])
    heading = np.concatenate([t.heading for t in tracks])
    length = np.concatenate([np.full(len(t), t.length) for t in tracks])
    width = np.concatenate([np.full(len(t), t.width) for t in tracks])
    # Backward-difference speed: what a constant-velocity extrapolation may know at frame t.
    speed = np.concatenate([np.r_[t.speed[:1], t.speed[:-1]] for t in tracks])
    order = np.lexsort((vid, frames))
    first, last = int(frames.min()), int(frames.max())
    counts = np.bincount(frames[order] - first, minlength=last - first + 1)
    offsets = np.r_[0, np.cumsum(counts)].astype(np.int64)
    boxes = np.column_stack([centre, heading, length, width, speed])[order].astype(np.float32)
    return SlotVehicles(first, offsets, boxes, vid[order])


def _sources(config: BuildConfig, tmp: Path) -> tuple[Path, list[dict]]:
    """A directory of trajectories-<slot>.txt for `World` and the sources' provenance."""
    sources = []
    if config.data_dir is not None:
        for slot in config.slots:
            path = config.data_dir / f"trajectories-{slot}.txt"
            if not path.is_file():
                raise InputError(f"{path}: no trajectories file for slot {slot} (--data {config.data_dir})")
            sidecar = path.with_suffix(".json")  # our recordings carry their provenance beside them
            sources.append({"slot": slot, "path": str(path.resolve()),
                            "sidecar": str(sidecar.resolve()) if sidecar.is_file() else None})
        return config.data_dir, sources
    from cosim.record import default_slot_path, slot_spec

    src = tmp / "sources"
    src.mkdir()
    for slot in config.slots:
        try:
            slot_spec(slot)
        except ValueError as exc:
            raise InputError(f"--slots: {exc}") from None
        path = default_slot_path(slot, minutes=config.record_minutes, seed=config.record_seed)
        (src / f"trajectories-{slot}.txt").symlink_to(path)
        sidecar = path.with_suffix(".json")
        sources.append({"slot": slot, "path": str(path), "recorded_now_or_cached": True,
                        "minutes": config.record_minutes, "seed": config.record_seed,
                        "sidecar": str(sidecar) if sidecar.is_file() else None})
    return src, sources


OWNER_FILE = "BUILDER_PID"
"""In a build's hidden `.OUT.partial-*` directory: the building process's pid (a later build removes the
directory once that process is gone)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_partials(out: Path) -> list[Path]:
    """Remove the `.OUT.partial-*` directories a killed build of `out` left behind (their builder is gone;
    one without an owner file predates it, and is stale too); a live build's is kept.  -> removed."""
    removed = []
    for d in sorted(out.parent.glob(f".{out.name}.partial-*")):
        try:
            pid = int((d / OWNER_FILE).read_text().strip())
        except (OSError, ValueError):
            pid = None
        if pid is not None and _alive(pid):
            continue
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
        print(f"note: removed {d}, left by a build that was stopped", file=sys.stderr)
    return removed


def build(config: BuildConfig) -> dict:
    """Build the dataset of `config` into config.out; returns the manifest."""
    from cosim.ngsim import NgsimFormatError
    from cosim.runtime.world import World

    t_start = time.perf_counter()
    out = Path(config.out)
    if (out / "manifest.json").exists() and not config.overwrite:
        raise InputError(f"{out}: already holds a dataset (pass --overwrite to replace it)")
    if config.min_frames < 2:
        raise InputError(f"--min-frames must be >= 2, got {config.min_frames}")
    if not config.slots or len(set(config.slots)) != len(config.slots):
        raise InputError(f"--slots: need distinct slot names, got {','.join(config.slots)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    (tmp / OWNER_FILE).write_text(f"{os.getpid()}\n")
    try:
        manifest = _build_into(config, tmp, World, NgsimFormatError, t_start)
        if out.exists():
            shutil.rmtree(out)
        shutil.rmtree(tmp / "sources", ignore_errors=True)
        (tmp / OWNER_FILE).unlink()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _build_into(config: BuildConfig, tmp: Path, World, NgsimFormatError, t_start: float) -> dict:
    src_dir, sources = _sources(config, tmp)
    world = World(src_dir)
    counts = {k: 0 for k in ("vehicles", "skipped_short", "skipped_no_valid_frames", "actions", "clipped_a0",
                             "clipped_a1")}
    per_slot, episodes, tables, bad_rows = {}, [], {}, {}
    for s, slot in enumerate(config.slots):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                log = world.log(slot)
            except NgsimFormatError as exc:
                raise InputError(str(exc)) from None
            except (FileNotFoundError, ValueError) as exc:
                raise InputError(f"{world.slot_path(slot) if config.data_dir else slot}: {exc}") from None
        bad_rows[slot] = [str(w.message) for w in caught]
        for w in caught:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        before = dict(counts)
        eps = slot_episodes(log, s, config.min_frames, counts, config.max_vehicles)
        per_slot[slot] = {k: counts[k] - before[k] for k in counts}
        per_slot[slot].update(episodes=len(eps), frames=int(sum(len(e.states) for e in eps)))
        episodes += eps
        tables[slot] = slot_vehicles(log)
        src = next(x for x in sources if x["slot"] == slot)
        src["sha256"] = sha256_file(Path(src["path"]))
        src["bytes"] = Path(src["path"]).stat().st_size
    if not episodes:
        raise InputError(f"slots {','.join(config.slots)}: no vehicle has {config.min_frames} valid frames")
    t_episodes = time.perf_counter() - t_start

    # -- arrays --------------------------------------------------------------------------------------
    n_eps = len(episodes)
    lens = np.array([len(e.states) for e in episodes], dtype=np.int64)
    offsets = np.r_[0, np.cumsum(lens)[:-1]].astype(np.int64)
    n_rows = int(lens.sum())
    table = np.column_stack([[e.slot for e in episodes], [e.vehicle_id for e in episodes],
                             [e.first_frame for e in episodes], lens, offsets]).astype(np.int64)
    sizes = np.array([[e.length, e.width] for e in episodes], dtype=np.float32)
    states = np.concatenate([e.states for e in episodes])
    actions = np.concatenate([e.actions for e in episodes])
    np.save(tmp / "episodes.npy", table)
    np.save(tmp / "car_sizes.npy", sizes)
    np.save(tmp / "states.npy", states)
    np.save(tmp / "actions.npy", actions)
    drift = np.concatenate([e.drift for e in episodes])
    np.save(tmp / "drift.npy", drift)
    np.save(tmp / "ego.npy", np.stack([ego_image(e.length, e.width) for e in episodes]))

    split = split_codes(n_eps, config.split_seed, config.split_fractions)
    np.save(tmp / "split.npy", split)

    train_rows = np.concatenate([np.arange(o, o + n) for o, n in zip(offsets[split == 0], lens[split == 0],
                                                                        strict=True)])
    tr_states = states[train_rows]
    tr_actions = actions[train_rows]
    tr_actions = tr_actions[~np.isnan(tr_actions).any(1)]
    normaliser = Normaliser(tuple(tr_states.mean(0).tolist()), tuple(tr_states.std(0, ddof=1).tolist()),
                            tuple(tr_actions.mean(0).tolist()), tuple(tr_actions.std(0, ddof=1).tolist()))

    for slot, tv in tables.items():
        np.save(tmp / f"vehicles-{slot}-offsets.npy", tv.offsets)
        np.save(tmp / f"vehicles-{slot}-boxes.npy", tv.boxes)
        np.save(tmp / f"vehicles-{slot}-ids.npy", tv.ids)
    smap = world.static_map
    np.save(tmp / "static_map.npy", smap.channels.cpu().numpy())

    # -- rendering and costs -----------------------------------------------------------------------
    t_render0 = time.perf_counter()
    spec = smap.spec
    if config.store_frames:
        _render_frames_and_costs(config, tmp, smap, tables, table, lens, offsets, sizes, states)
    t_render = time.perf_counter() - t_render0

    files = {}
    for p in sorted(tmp.glob("*.npy")):
        arr = np.load(p, mmap_mode="r", allow_pickle=False)
        files[p.name] = {"shape": list(arr.shape), "dtype": str(arr.dtype), "bytes": p.stat().st_size}
    manifest = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "code_version": code_version(),
        "torch_version": torch.__version__,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()
                   if k not in ("out", "overwrite", "progress", "chunk")},
        "slots": list(config.slots),
        "sources": sources,
        "ngsim_warnings": bad_rows,
        "raster_spec": dataclasses.asdict(spec),
        "static_map": {"origin": list(smap.origin), "cell": smap.cell,
                       "config": dataclasses.asdict(smap.config), "net_file": str(world.net_file),
                       "net_sha256": sha256_file(world.net_file)},
        "valid_centre_x": list(VALID_X),
        "smoothing_window": 15,
        "states": "cosim.sim.ego.log_states(track.rear, track.heading); speed steps clipped to ACCEL_BOUND "
                  "with tracking, positions re-integrated",
        "action_bounds": {"a0": kinematics.ACCEL_BOUND, "a1": kinematics.TURN_BOUND},
        "drift": drift_summary(drift, lens),
        "counts": {
            "episodes": n_eps,
            "frames": n_rows,
            "vehicles": counts["vehicles"],
            "skipped_short": counts["skipped_short"],
            "skipped_no_valid_frames": counts["skipped_no_valid_frames"],
            "min_frames": config.min_frames,
            "actions": counts["actions"],
            "clipped_a0": counts["clipped_a0"],
            "clipped_a1": counts["clipped_a1"],
            "per_slot": per_slot,
            "per_split": {name: {"episodes": int((split == k).sum()),
                                 "frames": int(lens[split == k].sum())} for k, name in enumerate(SPLITS)},
        },
        "split": {"seed": config.split_seed,
                  "method": "numpy.random.default_rng(seed).permutation(episodes); first floor(0.8 E) train, "
                            "next floor(0.1 E) val, rest test",
                  "fractions": list(config.split_fractions)},
        "normaliser": normaliser.to_dict(),
        "normaliser_note": "train split: states over all frames, actions over all frames with a next state; "
                           "std with ddof=1 (torch.std)",
        "vehicle_tables": {slot: {"first_frame": tv.first_frame, "frames": tv.n_frames, "rows": len(tv.ids)}
                           for slot, tv in tables.items()},
        "frames_stored": config.store_frames,
        "costs_stored": config.store_frames,
        "timings_s": {"episodes": round(t_episodes, 1), "render_and_costs": round(t_render, 1),
                      "total": round(time.perf_counter() - t_start, 1)},
        "files": files,
        "bytes_total": int(sum(f["bytes"] for f in files.values())),
    }
    text = json.dumps(manifest, indent=2) + "\n"
    (tmp / "manifest.json").write_text(text)
    return json.loads(text)  # as a reader sees it (tuples become lists)


def _render_frames_and_costs(config: BuildConfig, tmp: Path, smap, tables: dict, table: np.ndarray,
                             lens: np.ndarray, offsets: np.ndarray, sizes: np.ndarray,
                             states: np.ndarray) -> None:
    """frames.npy (N, 3, rows, cols) uint8 and costs.npy (N, 3) float32 of every row, rendered in chunks
    with the loader's own renderer (a boxes-only build skips this: the loader renders both per batch)."""
    spec = smap.spec
    n_rows = int(lens.sum())
    frames = np.lib.format.open_memmap(tmp / "frames.npy", mode="w+", dtype=np.uint8,
                                       shape=(n_rows, 3, spec.rows, spec.cols))
    costs = np.empty((n_rows, 3), dtype=np.float32)
    row_slot = np.repeat(table[:, 0], lens)
    row_vid = np.repeat(table[:, 1], lens)
    row_frame = np.repeat(table[:, 2] - offsets, lens) + np.arange(n_rows)
    row_len = torch.from_numpy(np.repeat(sizes[:, 0], lens).astype(np.float64))
    row_wid = torch.from_numpy(np.repeat(sizes[:, 1], lens).astype(np.float64))
    st = torch.from_numpy(states)
    bar = None
    if config.progress:
        from tqdm import tqdm

        bar = tqdm(total=n_rows, unit="frame", desc="rendering", mininterval=2.0)
    for a in range(0, n_rows, config.chunk):
        b = min(a + config.chunk, n_rows)
        for s in np.unique(row_slot[a:b]):
            sel = np.flatnonzero(row_slot[a:b] == s) + a
            lo, hi = int(sel[0]), int(sel[-1]) + 1  # rows of one slot are contiguous
            img = render_scenes(smap, tables[config.slots[int(s)]], row_frame[lo:hi], st[lo:hi],
                                row_len[lo:hi], row_vid[lo:hi])
            costs[lo:hi] = frame_costs(img, row_len[lo:hi], row_wid[lo:hi], st[lo:hi, 4]).numpy()
            frames[lo:hi] = img.numpy()
        if bar is not None:
            bar.update(b - a)
    if bar is not None:
        bar.close()
    frames.flush()
    del frames
    np.save(tmp / "costs.npy", costs)
