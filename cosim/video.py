"""Pictures for people: an episode as a GIF (or MP4) of its rasters beside a top-down view of the road.

Raster colours follow PPUU's: lane markings red, other vehicles green, off-road blue, the ego's own
footprint white.  The top-down view shows the road around the ego (lane markings, every vehicle's box)
in the world frame, x to the right, each box coloured by what drove it at that step
(`EpisodeTrace.labels`, `CONTROLLER_COLOURS`): the ego orange, learned-policy cars purple (pale purple
while they still follow their log for the 2 s of context), planner-driven cars teal, other controllers
(IDM, keep-lane, expert) olive, replayed cars grey, SUMO-driven cars blue; a legend names the ones
present, with their counts.
"""

from __future__ import annotations

import logging
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from cosim.collision import box_corners
from cosim.episode import LOG_CONTEXT

logger = logging.getLogger(__name__)

CONTROLLER_COLOURS: dict[str, tuple[int, int, int]] = {
    "ego": (255, 127, 14),
    "policy": (148, 52, 210),
    "policy-log": (214, 180, 240),
    "planner": (23, 166, 160),
    "controller": (150, 150, 30),
    "replay": (140, 140, 156),  # not a neutral grey: anti-aliased text and lines are
    "sumo": (31, 100, 220),
    "other": (0, 0, 0),
}
"""RGB of each kind of driver (`controller_kind`)."""

KIND_NAMES = {
    "ego": "ego", "policy": "learned policy", "policy-log": "learned, log context (first 2 s)",
    "planner": "MPC planner", "controller": "controller", "replay": "replayed (log)",
    "sumo": "SUMO-driven", "other": "unknown",
}
"""Legend text of each kind."""

COUNT_NAMES = {"ego": "ego", "policy": "learned", "policy-log": "learned on log", "planner": "MPC",
               "controller": "controller", "replay": "replayed", "sumo": "SUMO", "other": "unknown"}
"""Short names of the kinds in each frame's counts."""

def controller_kind(label: str) -> str:
    """The colour class of an `EpisodeTrace.labels` entry: 'replay', 'sumo', 'policy' (a learned
    policy, 'METHOD@CHECKPOINT#HASH'), 'policy-log' (one still on its log), 'planner' (MPC), 'controller'
    (any other controller) or 'other' ('?': not known): the kinds of ppuu.control.catalog."""
    from ppuu.control.catalog import CATALOG

    if label in ("replay", "sumo"):
        return label
    if not label or label == "?":
        return "other"
    base = label.removesuffix(LOG_CONTEXT)
    name = base.partition("@")[0].partition("=")[0]
    kind = CATALOG[name].kind if name in CATALOG else ""
    if kind == "policy":
        return "policy-log" if base != label else "policy"
    if kind == "planner":
        return "planner"
    return "controller"


def raster_to_rgb(raster: np.ndarray, scale: int = 3) -> np.ndarray:
    """(4, 117, 24) uint8 raster -> (117*scale, 24*scale, 3) uint8 RGB image (row 0 ahead, at the top)."""
    r = raster.astype(np.float32) / 255.0
    rgb = np.stack([r[0], r[1], r[2]], axis=-1)
    rgb = np.maximum(rgb, r[3][..., None])  # the ego in white
    img = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return img.repeat(scale, 0).repeat(scale, 1)


def _short(label: str) -> str:
    """'cfm-km-pl@cfm-km-pl-cpu-s1#ab12...' -> 'cfm-km-pl@cfm-km-pl-cpu-s1' (the legend has no room for
    the hash; the record keeps it)."""
    base = label.removesuffix(LOG_CONTEXT)
    return base.partition("#")[0].rsplit("/", 1)[-1]


def _y_window(y: float, lo: float, hi: float, half: float, margin: float = 2.0) -> tuple[float, float]:
    """The y range [m] of the top-down view: 2 * half wide around the ego's y, shifted to stay within the
    road's extent [lo, hi] (plus a margin) where it can, so that an ego near the edge keeps the road in
    view."""
    top = min(y + half, hi + margin)
    bottom = min(max(top - 2 * half, lo - margin), y - 3.0)  # the ego stays 3 m inside the view
    return bottom, bottom + 2 * half


def render_frames(trace, world, title: str = "", every: int = 1, half_width: float = 60.0,
                  dpi: int = 80, progress: bool = False) -> list[np.ndarray]:
    """The video's frames: (H, W, 3) uint8 RGB images of every `every`-th recorded step of an episode
    (`cosim.episode.EpisodeTrace`): its raster on the left, the road around the ego on the right, each
    vehicle coloured by what drove it (`controller_kind`; a trace without labels draws every car as
    'other').  progress: a tqdm bar over the frames on stderr.

    The figure is drawn in full once; each frame then redraws only the two axes over that background
    (blitting: the legend and the figure's frame are not laid out again).  The same pixels; the drawing
    alone 44 -> 36 ms of CPU a frame on a 300-step trace, interleaved A/B; the GIF's encoding (~26 ms a
    frame) and the axes' ticks and title, laid out anew as the view moves, are most of what is left, and
    end to end the difference is within a shared machine's noise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Patch

    if not trace.rasters:
        raise ValueError("the episode recorded no frames (EpisodeConfig.record_frames was off?)")
    colours = {k: np.array(c) / 255.0 for k, c in CONTROLLER_COLOURS.items()}
    kinds_seen: dict[str, set[str]] = {}
    for labels in trace.labels:
        for lab in set(labels):
            kinds_seen.setdefault(controller_kind(lab), set()).add(_short(lab))
    fig = plt.figure(figsize=(9.0, 3.6), dpi=dpi)
    ax_r = fig.add_axes([0.01, 0.02, 0.12, 0.9])
    ax_t = fig.add_axes([0.17, 0.27, 0.81, 0.63])
    lines = LineCollection([m.points for m in world.roadmap.markings], colors="0.35", linewidths=0.8)
    ax_t.add_collection(lines)
    for poly in world.roadmap.drivable:
        ax_t.fill(poly[:, 0], poly[:, 1], color="0.92", zorder=0)
    # No antialiasing: every pixel inside a box has its kind's exact colour (the tests read them).
    cars = PolyCollection([], edgecolors="none", antialiaseds=False)
    ego = PolyCollection([], facecolors=[colours["ego"]], edgecolors="none", antialiaseds=False)
    ax_t.add_collection(cars)
    ax_t.add_collection(ego)
    ax_t.set_aspect("equal")
    ax_t.set_xlabel("x [m]", fontsize=7, labelpad=1)
    ax_t.set_ylabel("y [m]", fontsize=7)
    ax_t.tick_params(labelsize=6)
    img = ax_r.imshow(raster_to_rgb(trace.rasters[0], 1), interpolation="nearest")
    ax_r.set_axis_off()
    order = [k for k in CONTROLLER_COLOURS if k == "ego" or k in kinds_seen]
    handles = [Patch(color=colours[k], label=KIND_NAMES[k] if k in ("ego", "replay", "sumo", "other")
                     else f"{KIND_NAMES[k]}: {', '.join(sorted(kinds_seen[k]))}") for k in order]
    legend = fig.legend(handles=handles, loc="lower left", bbox_to_anchor=(0.17, 0.0), ncol=3, fontsize=6.5,
                        frameon=False, handlelength=1.2, columnspacing=1.0)
    y_lo = min(float(p[:, 1].min()) for p in world.roadmap.drivable)
    y_hi = max(float(p[:, 1].max()) for p in world.roadmap.drivable)
    half_height = 18.0  # [m]: with +-half_width along x, what the axes' box holds at equal aspect
    ax_t.set_animated(True)
    ax_r.set_animated(True)
    fig.canvas.draw()  # everything but the axes: the background of every frame
    background = fig.canvas.copy_from_bbox(fig.bbox)
    frames = []
    steps = range(0, len(trace.rasters), max(1, every))
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc="video frames", unit="frame", file=sys.stderr, leave=False, mininterval=0.5)
    for k in steps:
        centre, heading, length, width = trace.boxes[k]
        labels = trace.labels[k] if k < len(trace.labels) else ("?",) * len(centre)
        kinds = [controller_kind(lab) for lab in labels]
        cars.set_verts(list(box_corners(centre, heading, length, width)) if len(centre) else [])
        cars.set_facecolor([colours[c] for c in kinds] if kinds else "none")
        ec, eh, el, ew = trace.ego_boxes[k]
        ego.set_verts(list(box_corners(ec[None], eh[None], el, ew)))
        ax_t.set_xlim(ec[0] - half_width, ec[0] + half_width)
        ax_t.set_ylim(*_y_window(float(ec[1]), y_lo, y_hi, half_height))
        img.set_data(raster_to_rgb(trace.rasters[k], 1))
        count = Counter(kinds)
        counts = ", ".join(f"{COUNT_NAMES[c]} {count[c]}" for c in order if count.get(c))
        ax_t.set_title(f"{title}\nt = {k / 10:.1f} s   [{counts}]", fontsize=7)
        fig.canvas.restore_region(background)
        fig.draw_artist(ax_r)
        fig.draw_artist(ax_t)
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    legend.remove()
    plt.close(fig)
    return frames


def write_episode_video(trace, world, path: str | Path, title: str = "", every: int = 1,
                        fps: int = 10, half_width: float = 60.0, progress: bool = False) -> Path:
    """Write the recorded steps of an episode (`EpisodeTrace`) to a .gif or .mp4 file (`render_frames`);
    `fps` is the recording's rate (10 steps/s: real time), so `every` > 1 keeps real time.  progress: a
    tqdm bar over the frames as they are drawn; the encoding after it is announced on this module's
    logger (INFO)."""
    import imageio.v2 as imageio

    path = Path(path)
    frames = render_frames(trace, world, title=title, every=every, half_width=half_width, progress=progress)
    logger.info("  encoding %d frames into %s", len(frames), path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        imageio.mimsave(path, frames, duration=1000 / fps * max(1, every), loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps / max(1, every))
    return path
