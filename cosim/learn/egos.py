"""The egos of the learning dataset's test split: the episodes the policies and forward models never saw.

`write_test_egos` reads a dataset directory (ppuu.dataset: manifest.json, episodes.npy, split.npy) and
writes a small JSON list, committed as `DEFAULT_PATH`, so that evaluation never needs the dataset:

    {"format": "i80-cosim-test-egos", "version": 1,
     "dataset": {"manifest_sha256": ..., "built_utc": ..., "code_version": ..., "split": {...}, ...},
     "sources": {slot: {"sha256": <trajectories file>, "minutes": 15.0, "seed": 1}, ...},
     "egos": {slot: [[vehicle_id, start_frame], ...] sorted by start frame}, "skipped": {...}}

An ego is listed when its dataset episode is in the test split and the co-simulation can run it as an
episode (`cosim.runtime.world.World.episode_vehicles`: it enters the study area, is logged past the success
line, has the context plus 5 s of frames); start_frame is its first logged frame, the one
`scripts/evaluate.py` starts every episode from.  The episodes run on the dataset's sources, not on the
2-minute default recordings (vehicle ids are ids of one log): `EgoList.data_dir` gives a directory of them
(recorded into the cache on first use, like every recording) and refuses files whose sha256 is not the list's.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.errors import InputError

FORMAT = "i80-cosim-test-egos"
VERSION = 1
DEFAULT_PATH = Path(__file__).resolve().parents[1] / "data" / "test-egos.json"
"""The committed list (written by `python scripts/make_dataset.py test-egos`)."""


@dataclass(frozen=True)
class TestEgo:
    """One test-split ego: the key fields an episode of it needs."""

    __test__ = False  # not a pytest class

    slot: str
    vehicle_id: int
    start_frame: int
    """Its first logged frame (the episode's start_frame)."""


@dataclass(frozen=True)
class EgoList:
    """A loaded test-ego list."""

    __test__ = False

    path: Path
    egos: dict[str, tuple[TestEgo, ...]]
    """Per slot, sorted by start frame (then id)."""
    sources: dict[str, dict]
    """Per slot: sha256 of the trajectories file, and the recording's minutes and seed (or None for a
    user's file)."""
    manifest_sha256: str | None
    """Of the dataset the list was written from (None: the split was recomputed from the recordings)."""
    recomputed: dict | None = None
    """The `SplitConfig` settings the split was recomputed with (None: read from a dataset)."""

    @classmethod
    def load(cls, path: str | Path = DEFAULT_PATH) -> EgoList:
        """Read a list; an unreadable or foreign file is an `InputError` (one line)."""
        p = Path(path)
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"--egos-file {p}: no such file (write it: python scripts/make_dataset.py "
                             "test-egos --dataset DIR)") from None
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise InputError(f"--egos-file {p}: unreadable ({type(exc).__name__})") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT or d.get("version") != VERSION:
            raise InputError(f"--egos-file {p}: not a test-ego list (format {FORMAT!r} version {VERSION})")
        egos = {slot: tuple(TestEgo(slot, int(v), int(f)) for v, f in rows)
                for slot, rows in d["egos"].items()}
        return cls(p, egos, dict(d["sources"]), d["dataset"].get("manifest_sha256"),
                   d["dataset"].get("recomputed"))

    @property
    def slots(self) -> tuple[str, ...]:
        return tuple(self.egos)

    def select(self, slot: str, n: int) -> list[TestEgo]:
        """n egos of a slot spread evenly over its list (deterministic; all of them when n >= len), in
        start order, as `World.pick_vehicles` spreads its picks."""
        if slot not in self.egos:
            raise InputError(f"--slots {slot}: not in the test-ego list {self.path} (slots: "
                             f"{', '.join(self.slots)})")
        egos = self.egos[slot]
        if n >= len(egos):
            return list(egos)
        return [egos[i] for i in np.linspace(0, len(egos) - 1, n).round().astype(int)]

    def data_dir(self, slots) -> Path:
        """A directory of trajectories-<slot>.txt for `slots`: symlinks to the recordings the list was
        written from (`cosim.record.default_slot_path` with the list's minutes and seed, recorded on
        first use), their sha256 checked against the list's."""
        from cosim.record import cache_dir, default_slot_path, sidecar_of, verified_sha256

        ident = hashlib.sha256("".join(self.sources[s]["sha256"] for s in slots).encode()).hexdigest()
        out = cache_dir() / f"test-egos-{ident[:12]}"
        out.mkdir(parents=True, exist_ok=True)
        for slot in slots:
            src = self.sources[slot]
            if src.get("minutes") is None:
                raise InputError(f"--egos test: slot {slot} of {self.path} came from a user's file, not a "
                                 "recording; pass that directory as --data")
            path = default_slot_path(slot, minutes=float(src["minutes"]), seed=int(src["seed"]))
            for target, link in ((path, out / f"trajectories-{slot}.txt"),
                                 (sidecar_of(path), out / f"trajectories-{slot}.json")):
                if target.is_file() and not (link.is_symlink() and os.readlink(link) == str(target)):
                    tmp = link.with_name(f".{link.name}.{os.getpid()}")
                    tmp.unlink(missing_ok=True)
                    tmp.symlink_to(target)
                    os.replace(tmp, link)  # atomic: parallel callers never see a missing link
            self.check_source(slot, verified_sha256(path))
        return out

    def check_source(self, slot: str, sha256: str) -> None:
        """The slot's trajectories must be the file the list was written from."""
        want = self.sources[slot]["sha256"]
        if sha256 != want:
            raise InputError(f"--egos test: slot {slot}'s trajectories (sha256 {sha256[:12]}) are not the "
                             f"ones {self.path} was written from ({want[:12]}): other data or a "
                             "re-recorded slot; rewrite the list (make_dataset.py test-egos)")


def test_egos_grid(episodes: int, slots: str | None = None, egos_file: str | Path | None = None,
                   data: str | Path | None = None) -> tuple[str, dict[str, list[tuple[int, int]]]]:
    """The egos of `evaluate.py --egos test`: (data directory, {slot: [(vehicle id, start frame), ...]})
    with `episodes` egos per slot (`EgoList.select`).  slots: comma-separated (None: the list's); data: the
    directory of the list's trajectories files (None: the recordings, `EgoList.data_dir`), checked."""
    from cosim.runtime import specs
    from cosim.runtime.world import get_world

    ego_list = EgoList.load(egos_file or DEFAULT_PATH)
    names = [s for s in slots.split(",") if s] if slots else list(ego_list.slots)
    chosen = {slot: [(e.vehicle_id, e.start_frame) for e in ego_list.select(slot, episodes)]
              for slot in names}
    if data is None:
        data = ego_list.data_dir(names)
    else:
        world = get_world(data)
        for slot in names:
            specs.check_slot(world, slot)
            ego_list.check_source(slot, world.slot_sha256(slot))
    return str(data), chosen


test_egos_grid.__test__ = False  # not a pytest test


def _build_default(name: str):
    """The default of `cosim.learn.dataset_build.BuildConfig` field `name`: the split is recomputed with the
    build's own settings, so the two cannot drift apart."""
    from cosim.learn.dataset_build import BuildConfig

    return BuildConfig.__dataclass_fields__[name].default


@dataclass(frozen=True)
class SplitConfig:
    """What determines a dataset's episodes and split (`cosim.learn.dataset_build.BuildConfig`'s fields of
    them, with its defaults), for recomputing the split from the recordings alone (`write_test_egos`
    without a dataset)."""

    slots: tuple[str, ...] = ("0400-0415", "0500-0515", "0515-0530")
    minutes: float = _build_default("record_minutes")
    """Recording length of each slot [min] (`BuildConfig.record_minutes`)."""
    seed: int = _build_default("record_seed")
    """Recording seed (`BuildConfig.record_seed`)."""
    min_frames: int = _build_default("min_frames")
    split_seed: int = _build_default("split_seed")
    fractions: tuple[float, float] = _build_default("split_fractions")
    max_vehicles: int | None = _build_default("max_vehicles")


def recomputed_split(world, config: SplitConfig) -> tuple[np.ndarray, np.ndarray]:
    """(episodes (E, 3) int64: slot index, vehicle id, first valid frame; split codes (E,) int8) exactly as
    `cosim.learn.dataset_build.build` makes them (the same `cosim.learn.log_episodes.slot_episodes` and
    `split_codes`, without rendering anything)."""
    from collections import defaultdict

    from cosim.learn.dataset_build import split_codes
    from cosim.learn.log_episodes import slot_episodes

    counts: dict = defaultdict(int)
    eps = []
    for s, slot in enumerate(config.slots):
        eps += slot_episodes(world.log(slot), s, config.min_frames, counts, config.max_vehicles)
    table = np.array([[e.slot, e.vehicle_id, e.first_frame] for e in eps], dtype=np.int64).reshape(-1, 3)
    return table, split_codes(len(eps), config.split_seed, config.fractions)


def write_test_egos(dataset: str | Path | None, out: str | Path = DEFAULT_PATH,
                    data_dir: str | Path | None = None, command: str = "",
                    recompute: SplitConfig | None = None) -> dict:
    """Write the test-ego list of a dataset directory to `out`; returns the JSON object written.

    dataset: the dataset directory (its manifest, episodes.npy and split.npy), or None to recompute the
    episodes and split from the recordings with `recompute` (`recomputed_split`: what a build of that
    configuration writes; provenance then says so, and holds no manifest hash).
    data_dir: the directory of the trajectories files where they were a user's (--data of the build);
    None for our recordings (re-recorded from the minutes and seed if not cached).
    command: the command line that wrote it (provenance).
    """
    from cosim.record import default_slot_path
    from cosim.runtime.world import World
    from ppuu.checkpoints import sha256_file
    from ppuu.dataset_store import SPLITS

    if dataset is not None:
        root = Path(dataset)
        mpath = root / "manifest.json"
        if not mpath.is_file():
            raise InputError(f"--dataset {root}: no manifest.json (not a dataset directory)")
        raw = mpath.read_bytes()
        manifest = json.loads(raw)
        plan = [(src["slot"], src.get("minutes"), src.get("seed"), src.get("path"))
                for src in manifest["sources"]]
        slot_names = list(manifest["slots"])
    else:
        recompute = recompute or SplitConfig()
        plan = [(slot, recompute.minutes, recompute.seed, None) for slot in recompute.slots]
        slot_names = list(recompute.slots)

    links = Path(tempfile.mkdtemp(prefix="test-egos-sources-"))
    sources, egos, skipped = {}, {}, {}
    try:
        for slot, minutes, seed, origin in plan:
            if data_dir is not None:
                path = Path(data_dir) / f"trajectories-{slot}.txt"
                if not path.is_file():
                    raise InputError(f"--data {data_dir}: no trajectories-{slot}.txt")
            elif minutes is not None:
                path = default_slot_path(slot, minutes=float(minutes), seed=int(seed))
            else:
                raise InputError(f"slot {slot} came from {origin}; pass its directory as --data")
            (links / f"trajectories-{slot}.txt").symlink_to(Path(path).resolve())
        world = World(links)
        if dataset is not None:
            table = np.load(root / "episodes.npy", allow_pickle=False)[:, :3]
            split = np.load(root / "split.npy", allow_pickle=False)
        else:
            table, split = recomputed_split(world, recompute)
        test = table[split == SPLITS.index("test")]
        for slot, minutes, seed, _ in plan:
            mine = data_dir is None
            sources[slot] = {"sha256": world.slot_sha256(slot), "minutes": float(minutes) if mine else None,
                             "seed": int(seed) if mine else None}
            ids = {int(v) for v in test[test[:, 0] == slot_names.index(slot), 1]}
            runnable = _runnable_egos(world, slot, ids)
            egos[slot] = [[e.vehicle_id, e.start_frame] for e in runnable]
            skipped[slot] = len(ids) - len(runnable)
    finally:
        for p in links.iterdir():
            p.unlink()
        links.rmdir()
    if dataset is not None:
        prov = {"root": str(root.resolve()), "manifest_sha256": hashlib.sha256(raw).hexdigest(),
                "built_utc": manifest.get("built_utc"), "code_version": manifest.get("code_version"),
                "split": manifest.get("split"),
                "episodes_sha256": sha256_file(root / "episodes.npy"),
                "split_sha256": sha256_file(root / "split.npy")}
    else:
        from dataclasses import asdict

        from cosim.version import code_version

        settings = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(recompute).items()}
        prov = {"manifest_sha256": None, "code_version": code_version(), "recomputed": settings,
                "note": "episodes and split recomputed from the recordings (cosim.learn.egos."
                        "recomputed_split: log_episodes.slot_episodes + dataset_build.split_codes, what "
                        "`make_dataset.py "
                        "episodes` with these settings writes), not read from a dataset directory"}
    prov.update(episodes=int(len(table)), test_episodes=int(len(test)))
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "written_by": command,
        "dataset": prov,
        "criterion": "test-split episode (split.npy == 2) whose vehicle World.episode_vehicles accepts; "
                     "start_frame = the vehicle's first logged frame",
        "sources": sources,
        "skipped": skipped,
        "egos": egos,
    }
    # One line per ego: the list stays readable and its diffs small.
    head = json.dumps({k: v for k, v in doc.items() if k != "egos"}, indent=1)[:-2]
    body = ",\n".join(f'  {json.dumps(slot)}: [\n' + ",\n".join(f"   {json.dumps(r)}" for r in rows) + "\n  ]"
                      for slot, rows in egos.items())
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(f'{head},\n "egos": {{\n{body}\n }}\n}}\n')
    return json.loads(Path(out).read_text())


def split_egos(split: str, per_slot: int, egos_file: str | Path | None = None,
               data: str | Path | None = None) -> tuple[str, list[TestEgo]]:
    """Egos of any split of the learning data - 'val' for closed-loop validation during training, where
    the test egos must stay unseen - on the recordings the committed list was written from.

    The split is recomputed (`recomputed_split`) with the settings the list records (its provenance's
    `recomputed`, else `SplitConfig()`), so it is the split the dataset build of those settings writes;
    the recordings' sha256 are checked against the list's.  Returns (data directory, egos): `per_slot`
    egos per slot, the middles of equal parts of that slot's eligible vehicles of the split in start
    order (the first recorded minutes are an emptier road than the rest).  data: the directory of the
    list's trajectories files (None: the recordings, `EgoList.data_dir`), checked."""
    from cosim.runtime.world import get_world
    from ppuu.dataset_store import SPLITS

    if split not in SPLITS:
        raise InputError(f"split {split!r}: one of {', '.join(SPLITS)}")
    ego_list = EgoList.load(egos_file or DEFAULT_PATH)
    raw = ego_list.recomputed
    config = SplitConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}) if raw \
        else SplitConfig()
    if data is None:
        data = ego_list.data_dir(config.slots)
        world = get_world(data)
    else:
        world = get_world(data)
        for slot in config.slots:
            ego_list.check_source(slot, world.slot_sha256(slot))
    table, codes = _cached_split(world, config, [ego_list.sources[s]["sha256"] for s in config.slots])
    rows = table[codes == SPLITS.index(split)]
    chosen: list[TestEgo] = []
    for s, slot in enumerate(config.slots):
        egos = _runnable_egos(world, slot, {int(v) for v in rows[rows[:, 0] == s, 1]})
        if per_slot < len(egos):  # the middles of per_slot equal parts (not the slot's empty start)
            egos = [egos[i] for i in ((np.arange(per_slot) + 0.5) * len(egos) / per_slot).astype(int)]
        chosen += egos
    return str(data), chosen


def _runnable_egos(world, slot: str, ids: set[int]) -> list[TestEgo]:
    """The vehicles of `ids` the co-simulation can run as episodes (`World.episode_vehicles`), each
    starting at its first logged frame, sorted by that frame (then id)."""
    eligible = set(world.episode_vehicles(slot).tolist())
    log = world.log(slot)
    starts = sorted((int(log.track(v).frames[0]), v) for v in ids if v in eligible)
    return [TestEgo(slot, v, f) for f, v in starts]


def _cached_split(world, config: SplitConfig, sha256s: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """`recomputed_split`, kept in the recordings cache under a key of the trajectories' sha256 and the
    split settings: recomputing replays every vehicle's kinematics (~1-2 min for the three 15-minute
    slots), which a training run's closed-loop validation should not pay each time."""
    from dataclasses import asdict

    from cosim.record import cache_dir

    ident = json.dumps([sha256s, asdict(config)], sort_keys=True, default=list)
    path = cache_dir() / f"split-{hashlib.sha256(ident.encode()).hexdigest()[:16]}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return z["episodes"], z["split"]
    table, codes = recomputed_split(world, config)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.npz")
    np.savez(tmp, episodes=table, split=codes)
    os.replace(tmp, path)  # atomic: a parallel run reads a whole file or none
    return table, codes
