"""Pictures for people: an episode as a GIF (or MP4) that explains itself (`write_episode_video`).

What each frame holds, and its drawing, is `cosim.eval.video_frames`'s; what it says in words and colours
(the title, the drivers' colours, the outcome) is `cosim.eval.video_captions`'.  The last frame, which is
always the episode's last step, is held `HOLD_S`.

Formats: .gif with the base install (one fixed palette, `_PALETTE`, so every kind keeps its exact colour
from frame to frame); .mp4 (H.264) with the `video` extra (`pip install -c constraints.txt -e
".[video]"`: imageio-ffmpeg); `check_video_path` refuses anything else before an episode runs.
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cosim.errors import InputError
from cosim.eval.video_captions import CONTROLLER_COLOURS, OUTCOME_COLOURS
from cosim.eval.video_frames import CHANNELS, VIEW_COLOURS, iter_frames

logger = logging.getLogger(__name__)

HOLD_S = 1.5
"""How long the last frame (the outcome) stays up [s of playback]."""
VIDEO_EXTRA = 'pip install -c constraints.txt -e ".[video]"'
"""What installs the MP4 writer (imageio-ffmpeg)."""
GIF_SUFFIXES = (".gif",)
FFMPEG_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".webm")


# -- output -----------------------------------------------------------------------------------------


def has_mp4_writer() -> bool:
    """Whether imageio-ffmpeg (the `video` extra) is installed."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def check_video_path(path: str | Path) -> None:
    """InputError unless `path` names a format this install writes: .gif always, .mp4 (and .m4v, .mov,
    .mkv, .webm) with the `video` extra (VIDEO_EXTRA)."""
    suffix = Path(path).suffix.lower()
    if suffix in GIF_SUFFIXES:
        return
    if suffix not in FFMPEG_SUFFIXES:
        raise InputError(f"--video {path}: expected a .gif or .mp4 file")
    if not has_mp4_writer():
        raise InputError(f"--video {path}: {suffix} needs the video extra (imageio-ffmpeg): {VIDEO_EXTRA}; "
                         f"or write a .gif")


def _palette() -> list[tuple[int, int, int]]:
    """The GIF's colours (fewer than 256; index 255 is its transparent one, `_gif_frames`): the frame's
    own colours exactly, greys for anti-aliased text, ramps of red, green and blue and a 5-level colour
    cube for the raster."""
    cols = [*VIEW_COLOURS.values(), *CONTROLLER_COLOURS.values(), *OUTCOME_COLOURS.values(),
            *(c for _, c in CHANNELS)]
    cols += [(v, v, v) for v in range(8, 256, 12)]
    cols += [c for v in range(16, 256, 16) for c in ((v, 0, 0), (0, v, 0), (0, 0, v))]
    levels = (0, 64, 128, 191, 255)
    cols += [(r, g, b) for r in levels for g in levels for b in levels]
    return list(dict.fromkeys(cols))


GIF_TRANSPARENT = 255
"""Palette index of the pixels a GIF frame leaves as the frame before had them."""


def _gif_frames(frames: Iterator[np.ndarray]):
    """RGB frames -> PIL 'P' images of one palette (`_palette`, nearest colour, no dithering: every colour
    of the frame's own stays exact), each pixel equal to the frame before's made transparent
    (GIF_TRANSPARENT; shown with disposal 1, 'leave in place'): the road and the keys are written once,
    and the file is about half the size."""
    from PIL import Image

    cols = _palette()
    assert len(cols) < GIF_TRANSPARENT, len(cols)
    pal = Image.new("P", (1, 1))
    pal.putpalette([v for c in cols for v in c])  # len(cols) entries: nothing maps to the transparent one
    flat = [v for c in cols for v in c] + [0] * (3 * (256 - len(cols)))
    prev = None
    for f in frames:
        idx = np.asarray(Image.fromarray(f).quantize(palette=pal, dither=Image.Dither.NONE))
        out = idx.copy()
        if prev is not None:
            out[idx == prev] = GIF_TRANSPARENT
        prev = idx
        im = Image.fromarray(out, "P")
        im.putpalette(flat)
        yield im


def write_episode_video(trace, world, path: str | Path, title: str = "", every: int = 1, fps: int = 10,
                        result=None, progress: bool = False) -> Path:
    """Write the recorded steps of an episode (`EpisodeTrace`) to a .gif, or to an .mp4 with the `video`
    extra (`check_video_path`; `iter_frames`).  `fps` is the recording's rate (10 steps/s: real time),
    so `every` > 1 keeps real time; the last frame stays up HOLD_S longer.  result: the episode's
    `EpisodeResult`, for the title (controller, traffic, slot, ego, seed; `title` replaces the
    headline) and the outcome on the last frame.  progress: a tqdm bar over the frames as they are drawn
    and encoded; the end is announced on this module's logger (INFO)."""
    path = Path(path)
    check_video_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    every = max(1, every)
    frame_s = every / fps
    frames = iter_frames(trace, world, title=title, every=every, result=result, progress=progress)
    n = len(range(0, len(trace.rasters), every))
    if path.suffix.lower() in GIF_SUFFIXES:
        images = _gif_frames(frames)
        first = next(images)
        durations = [round(1000 * frame_s)] * (n - 1) + [round(1000 * (frame_s + HOLD_S))]
        first.save(path, save_all=True, append_images=images, duration=durations, loop=0, optimize=False,
                   transparency=GIF_TRANSPARENT, disposal=1)
    else:
        import imageio.v2 as imageio

        with imageio.get_writer(path, fps=1 / frame_s, macro_block_size=16, quality=7) as w:
            for f in frames:
                w.append_data(f)
            for _ in range(round(HOLD_S / frame_s)):
                w.append_data(f)
    logger.info("  wrote %d frames to %s", n, path)
    return path
