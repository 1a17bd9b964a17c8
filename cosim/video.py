"""Pictures for people: an episode as a GIF (or MP4) of its rasters beside a top-down view of the road.

Raster colours follow PPUU's: lane markings red, other vehicles green, off-road blue, the ego's own
footprint white.  The top-down view shows the road around the ego (lane markings, every vehicle's box,
the ego in orange) in the world frame, x to the right.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cosim.collision import box_corners


def raster_to_rgb(raster: np.ndarray, scale: int = 3) -> np.ndarray:
    """(4, 117, 24) uint8 raster -> (117*scale, 24*scale, 3) uint8 RGB image (row 0 ahead, at the top)."""
    r = raster.astype(np.float32) / 255.0
    rgb = np.stack([r[0], r[1], r[2]], axis=-1)
    rgb = np.maximum(rgb, r[3][..., None])  # the ego in white
    img = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return img.repeat(scale, 0).repeat(scale, 1)


def write_episode_video(trace, world, path: str | Path, title: str = "", every: int = 1,
                        fps: int = 10, half_width: float = 60.0) -> Path:
    """Write the recorded steps of an episode (`EpisodeTrace`) to a .gif or .mp4 file."""
    import imageio.v2 as imageio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection

    path = Path(path)
    if not trace.rasters:
        raise ValueError("the episode recorded no frames (EpisodeConfig.record_frames was off?)")
    fig = plt.figure(figsize=(9.0, 3.6), dpi=80)
    ax_r = fig.add_axes([0.01, 0.02, 0.12, 0.9])
    ax_t = fig.add_axes([0.17, 0.12, 0.81, 0.78])
    lines = LineCollection([m.points for m in world.roadmap.markings], colors="0.35", linewidths=0.8)
    ax_t.add_collection(lines)
    for poly in world.roadmap.drivable:
        ax_t.fill(poly[:, 0], poly[:, 1], color="0.92", zorder=0)
    cars = PolyCollection([], facecolors="tab:green", edgecolors="k", linewidths=0.3)
    ego = PolyCollection([], facecolors="tab:orange", edgecolors="k", linewidths=0.5)
    ax_t.add_collection(cars)
    ax_t.add_collection(ego)
    ax_t.set_aspect("equal")
    ax_t.set_xlabel("x [m]")
    ax_t.set_ylabel("y [m]")
    img = ax_r.imshow(raster_to_rgb(trace.rasters[0], 1), interpolation="nearest")
    ax_r.set_axis_off()
    frames = []
    for k in range(0, len(trace.rasters), max(1, every)):
        centre, heading, length, width = trace.boxes[k]
        cars.set_verts(list(box_corners(centre, heading, length, width)) if len(centre) else [])
        ec, eh, el, ew = trace.ego_boxes[k]
        ego.set_verts(list(box_corners(ec[None], eh[None], el, ew)))
        ax_t.set_xlim(ec[0] - half_width, ec[0] + half_width)
        ax_t.set_ylim(ec[1] - 14, ec[1] + 14)
        img.set_data(raster_to_rgb(trace.rasters[k], 1))
        ax_t.set_title(f"{title}  t = {k / 10:.1f} s", fontsize=8)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        imageio.mimsave(path, frames, duration=1000 / fps * max(1, every), loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps / max(1, every))
    return path
