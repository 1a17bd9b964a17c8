"""Episode keys and results: one flat record per episode (DESIGN.md §5), appended to JSONL.

A results file is appended and flushed record by record, so a killed batch loses nothing finished and
can resume by skipping keys already present (`completed_keys`).
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path

OUTCOMES = ("success", "collision", "off_road", "timeout", "log_exhausted", "error")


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
    """What identifies an episode: the same key and seed give the same result, bit for bit."""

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
    """First frame (None: the vehicle's first logged frame)."""
    checkpoint: str = ""
    """Hash of the controller's checkpoint, '' for none."""
    predictor: str = ""
    """Environment predictor of a planner ('constant-velocity', 'oracle', ...)."""
    options: str = ""
    """Controller overrides as 'name=value,...' (e.g. 'offroad_weight=28.8,warm_start=true'), '' for none."""
    sumo: str = ""
    """SUMO overrides as 'name=value,...' over `SumoConfig` fields (e.g. 'sublane_resolution=0.8')."""

    def id(self) -> str:
        return (f"{self.slot}/{self.vehicle_id}/{self.controller}/{self.traffic}/{self.seed}/"
                f"{self.start_frame}/{self.checkpoint}/{self.predictor}/{self.options}/{self.sumo}")


@dataclass(frozen=True)
class EpisodeResult:
    """The outcome and measurements of one episode (flat, JSON-serialisable)."""

    slot: str
    vehicle_id: int
    controller: str
    traffic: str
    seed: int
    start_frame: int
    checkpoint: str
    predictor: str
    code_version: str
    options: str
    """Controller overrides of the key ('' for the defaults)."""
    sumo: str
    """SUMO overrides of the key ('' for the defaults)."""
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

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @staticmethod
    def from_dict(d: dict) -> EpisodeResult:
        names = {f.name for f in fields(EpisodeResult)}
        d = {"options": "", "sumo": "", **d}  # records written before these fields existed
        return EpisodeResult(**{k: v for k, v in d.items() if k in names})

    @staticmethod
    def failed(key: EpisodeKey, error: str) -> EpisodeResult:
        """The record of an episode that could not even start (bad key, missing data, ...)."""
        return EpisodeResult(
            slot=key.slot, vehicle_id=int(key.vehicle_id), controller=key.controller, traffic=key.traffic,
            seed=int(key.seed), start_frame=int(key.start_frame or 0), checkpoint=key.checkpoint,
            predictor=key.predictor, code_version=code_version(), options=key.options, sumo=key.sumo,
            outcome="error",
            success=False,
            collision="", collision_with="", off_road=False, steps=0, time_s=0.0, distance_m=0.0,
            mean_speed=0.0, cost_proximity=0.0, cost_lane=0.0, cost_offroad=0.0, ms_per_step=0.0,
            ms_controller=0.0, sumo_collisions=0, final_x=0.0, error=error,
        )

    def key_id(self) -> str:
        return EpisodeKey(self.slot, self.vehicle_id, self.controller, self.traffic, self.seed,
                          self.start_frame, self.checkpoint, self.predictor, self.options, self.sumo).id()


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
    """All complete records of a JSONL file (a torn last line from a kill is ignored)."""
    out = []
    p = Path(path)
    if not p.exists():
        return out
    for line in p.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(EpisodeResult.from_dict(json.loads(line)))
        except (json.JSONDecodeError, TypeError):
            continue
    return out
