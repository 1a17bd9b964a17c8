"""Pictures for people: an episode as a GIF (or MP4) that explains itself.

Every frame (`FRAME_SIZE` pixels, drawn with numpy and PIL: the road once per road map, the title, keys
and legend once per video, then per frame only what moves) holds, top to bottom:

- a title band: the ego's controller, the traffic mix, slot, ego vehicle and seed (`episode_heading`;
  no hashes there: the checkpoints' go to the small print at the bottom right);
- the top-down view of the road around the ego in the world frame (x to the right, the direction of
  travel; y up, the ego's left), `PX_PER_M` pixels a metre, each vehicle's box coloured by what drove it
  at that step (`EpisodeTrace.labels` -> `controller_kind` -> `CONTROLLER_COLOURS`): the ego orange,
  learned-policy cars purple (pale purple while they still follow their log for the 2 s of context),
  planner-driven cars teal, other controllers (IDM, keep-lane, expert) olive, replayed cars grey,
  SUMO-driven cars blue; the dashed box is the ground the ego's raster covers;
- under it, at the same scale and lined up with the ego, the ego's raster: the 117 x 24 observation
  its controller reads, rows along the heading, turned to the view's orientation (ahead to the right,
  the ego's left up: `raster_to_view`), PPUU's colours (`CHANNELS`: lane markings red, other vehicles
  green, off-road blue, the ego's footprint white) with their key on its left; on its right the clock,
  the ego's speed and who drives it (its log for the context, then its controller);
- a legend of the kinds of driver present (read from the controller catalog's kinds, so a new
  controller needs no entry here), each with how many of them are on the road at that step;
- on the last frame, which is always the episode's last step and is held `HOLD_S`, the outcome from the
  result record (`outcome_banner`: success, collision and where, off-road, timeout, ...).

Formats: .gif with the base install (one fixed palette, `_PALETTE`, so every kind keeps its exact colour
from frame to frame); .mp4 (H.264) with the `video` extra (`pip install -c constraints.txt -e
".[video]"`: imageio-ffmpeg); `check_video_path` refuses anything else before an episode runs.
"""

from __future__ import annotations

import importlib.util
import logging
import re
import sys
from collections import Counter
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import numpy as np

from cosim.errors import InputError
from cosim.runtime.collision import box_corners
from cosim.runtime.episode import LOG_CONTEXT
from cosim.sim.render import raster_to_rgb
from ppuu.kinematics import DT
from ppuu.raster_spec import DEFAULT_SPEC

logger = logging.getLogger(__name__)

CONTROLLER_COLOURS: dict[str, tuple[int, int, int]] = {
    "ego": (255, 127, 14),
    "policy": (148, 52, 210),
    "policy-log": (214, 180, 240),
    "planner": (23, 166, 160),
    "controller": (150, 150, 30),
    "replay": (140, 140, 156),  # not a neutral grey: anti-aliased text is
    "sumo": (31, 100, 220),
    "other": (0, 0, 0),
}
"""RGB of each kind of driver (`controller_kind`)."""

CATALOG_KINDS = {"policy": "policy", "planner": "planner", "baseline": "controller", "expert": "controller",
                 "plugin": "controller"}
"""The colour class of each kind of `ppuu.control.catalog` entry (every one of its KINDS)."""

KIND_NAMES = {
    "ego": "ego", "policy": "learned policy", "policy-log": "learned, on its log (first 2 s)",
    "planner": "MPC planner", "controller": "controller", "replay": "replayed (the log)",
    "sumo": "SUMO-driven", "other": "unknown",
}
"""Legend text of each kind (the kinds that name controllers add their names)."""

CHANNELS = (("lanes", (255, 0, 0)), ("vehicles", (0, 255, 0)), ("off-road", (0, 0, 255)),
            ("ego", (255, 255, 255)))
"""The raster's channels (`ppuu.raster_spec`: 0 lane markings, 1 other vehicles, 2 off-road, 3 the ego's
footprint) and the colour each is drawn in."""

OUTCOME_COLOURS = {"success": (44, 160, 44), "collision": (214, 39, 40), "off_road": (160, 40, 120),
                   "timeout": (230, 160, 0), "log_exhausted": (110, 110, 110), "error": (0, 0, 0)}
"""Colour of the banner of each outcome (`cosim.runtime.results.OUTCOMES`)."""

VIEW_COLOURS = {"offroad": (196, 212, 190), "road": (235, 235, 235), "marking": (89, 89, 89),
                "footprint": (60, 60, 60), "outline": (40, 40, 40), "text": (0, 0, 0),
                "small": (110, 110, 110), "paper": (255, 255, 255)}
"""RGB of the rest of a frame (the road's are `cosim.runtime.env.TOPDOWN_COLOURS`')."""

RASTER_SCALE = 4
"""Pixels of the video per raster pixel."""
FRAME_SIZE = (496, 960)
"""(rows, columns) of a frame [px]: multiples of 16, as video encoders like."""
HOLD_S = 1.5
"""How long the last frame (the outcome) stays up [s of playback]."""
VIDEO_EXTRA = 'pip install -c constraints.txt -e ".[video]"'
"""What installs the MP4 writer (imageio-ffmpeg)."""
GIF_SUFFIXES = (".gif",)
FFMPEG_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".webm")


PX_PER_M = RASTER_SCALE / DEFAULT_SPEC.pixel
"""Scale of the top-down view [px/m] (6.48): RASTER_SCALE pixels per raster pixel, so that the raster under
the view is drawn at the view's scale."""

# -- what a frame says ------------------------------------------------------------------------------


def controller_kind(label: str) -> str:
    """The colour class of an `EpisodeTrace.labels` entry: 'replay', 'sumo', 'policy' (a learned
    policy, 'METHOD@CHECKPOINT#HASH'), 'policy-log' (one still on its log), 'planner' (MPC), 'controller'
    (any other controller) or 'other' ('?': not known), from the entry's kind in ppuu.control.catalog
    (`CATALOG_KINDS`)."""
    from ppuu.control.catalog import CATALOG

    if label in ("replay", "sumo"):
        return label
    if not label or label == "?":
        return "other"
    base = label.removesuffix(LOG_CONTEXT)
    name = base.partition("@")[0].partition("=")[0]
    kind = CATALOG_KINDS.get(CATALOG[name].kind, "controller") if name in CATALOG else "controller"
    return "policy-log" if kind == "policy" and base != label else kind


def raster_to_view(raster: np.ndarray, scale: int = RASTER_SCALE) -> np.ndarray:
    """(4, 117, 24) uint8 raster -> (24*scale, 117*scale, 3) uint8 RGB in the top-down view's orientation
    for an ego heading along +x: ahead (raster row 0) on the right, the ego's left (column 0) at the top.
    new[j, c] = rgb[116 - c, j]."""
    return np.ascontiguousarray(raster_to_rgb(raster, 1)[::-1].transpose(1, 0, 2)).repeat(scale, 0).repeat(
        scale, 1)


def _short(label: str) -> str:
    """'cfm-km-pl@cfm-km-pl-cpu-s1#ab12...' -> 'cfm-km-pl@cfm-km-pl-cpu-s1' (the record keeps the hash)."""
    base = label.removesuffix(LOG_CONTEXT).partition("#")[0]
    name, at, ckpt = base.partition("@")
    return name + at + Path(ckpt).name.removesuffix(".safetensors") if at else name


def _traffic_text(traffic: str) -> str:
    """'replay:0.2,sumo:0.2,cfm-km-pl@x#ab:0.6' -> 'replay 20 %, sumo 20 %, cfm-km-pl 60 %'."""
    parts = []
    for item in filter(None, traffic.split(",")):
        m = re.fullmatch(r"(.+?)(?::([0-9.]+))?", item.strip())
        name = _short(m.group(1)).partition("@")[0]
        parts.append(({"replay": "replayed", "sumo": "SUMO"}.get(name, name), float(m.group(2)) if m.group(2)
                      else None))
    total = sum(s for _, s in parts if s is not None)
    if len(parts) < 2 or total <= 0 or any(s is None for _, s in parts):
        return ", ".join(n for n, _ in parts)
    return ", ".join(f"{n} {100 * s / total:.0f} %" for n, s in parts)


def episode_heading(key, title: str = "") -> tuple[str, str, str]:
    """(headline, details, small print) of an episode's `EpisodeKey` (or `EpisodeResult`): who drives
    the ego among what traffic; slot, ego vehicle, seed, protocol and any predictor or options; the
    checkpoint hashes the title leaves out (the record holds them, and the code version).  title: a
    headline of its own (the details then name the controller and the traffic)."""
    traffic = _traffic_text(key.traffic)
    controller = key.controller + (f" ({key.predictor} predictor)" if key.predictor else "")
    headline = title or f"ego {key.controller}, vehicle {key.vehicle_id} | traffic {traffic}"
    details = [f"controller {controller}"] if title else [f"predictor {key.predictor}"] * bool(key.predictor)
    details += [f"traffic {traffic}"] * bool(title and key.traffic != "scenario")  # a scenario's title says
    details += [f"slot {key.slot}", f"ego vehicle {key.vehicle_id}", f"seed {key.seed}",
                f"protocol {key.protocol}"]
    details += [f"options {key.options}"] * bool(key.options) + [f"SUMO {key.sumo}"] * bool(key.sumo)
    hashes = [f"ego weights #{key.checkpoint[:12]}"] * bool(key.checkpoint)
    hashes += [f"{_short(t)}#{t.partition('#')[2].partition(':')[0]}" for t in key.traffic.split(",")
               if "#" in t]
    return headline, " \u00b7 ".join(details), "  ".join(hashes)


def outcome_banner(result) -> tuple[str, tuple[int, int, int]]:
    """(text, colour) of an `EpisodeResult`'s outcome: what the last frame says."""
    o = result.outcome
    run = f"{result.distance_m:.0f} m in {result.time_s:.1f} s of control"
    if o == "success":
        text = f"SUCCESS: {run}"
    elif o == "collision":
        where = f" ({result.collision})" if result.collision else ""
        who = f" with vehicle {result.collision_with}" if result.collision_with else ""
        text = f"COLLISION{where}{who} after {run}"
    elif o == "off_road":
        text = f"OFF-ROAD after {run}"
    elif o == "timeout":
        text = f"TIMEOUT (the step limit): no collision, on the road, {run}"
    elif o == "log_exhausted":
        text = f"LOG ENDED: {run}"
    else:
        text = f"{o.upper().replace('_', ' ')}: {result.error or run}"[:90]
    return text, OUTCOME_COLOURS.get(o, OUTCOME_COLOURS["error"])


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


# -- drawing ----------------------------------------------------------------------------------------


@lru_cache(maxsize=16)
def _font(size: int, bold: bool = False):
    """DejaVu Sans (matplotlib's copy) at `size` px, else PIL's own scalable font."""
    from PIL import ImageFont

    spec = importlib.util.find_spec("matplotlib")
    for root in (spec.submodule_search_locations or []) if spec else []:
        path = Path(root) / "mpl-data" / "fonts" / "ttf" / f"DejaVuSans{'-Bold' if bold else ''}.ttf"
        if path.is_file():
            return ImageFont.truetype(str(path), size)
    return ImageFont.load_default(size)


@lru_cache(maxsize=4)
def _road_image(roadmap) -> tuple[np.ndarray, float, float]:
    """(image (rows, cols, 3) uint8 of the whole network and a margin at PX_PER_M, x of column 0's left
    edge, y of row 0's top edge [m]): off-road, drivable area, lane markings (solid 2 px; dashed 1 px, 3 m
    on, 9 m off).  Drawn once per road map (a fraction of a second)."""
    from PIL import Image, ImageDraw

    s = PX_PER_M
    pts = np.concatenate([np.asarray(p, float) for p in roadmap.drivable])
    margin = FRAME_SIZE[1] / s  # [m]: a whole view beyond the road's ends
    left, right = float(pts[:, 0].min()) - margin, float(pts[:, 0].max()) + margin
    top, bottom = float(pts[:, 1].max()) + 40.0, float(pts[:, 1].min()) - 40.0
    img = Image.new("RGB", (int(np.ceil((right - left) * s)), int(np.ceil((top - bottom) * s))),
                    VIEW_COLOURS["offroad"])
    draw = ImageDraw.Draw(img)

    def px(q: np.ndarray) -> list[tuple[float, float]]:
        return [((x - left) * s, (top - y) * s) for x, y in np.asarray(q, float)]

    for poly in roadmap.drivable:
        draw.polygon(px(poly), fill=VIEW_COLOURS["road"])
    for m in roadmap.markings:
        p = np.asarray(m.points, float)
        if m.kind != "dashed":
            draw.line(px(p), fill=VIEW_COLOURS["marking"], width=2)
            continue
        for a, b in zip(p[:-1], p[1:], strict=True):
            n = float(np.hypot(*(b - a)))
            for t0 in np.arange(0.0, n, 12.0):
                t1 = min(t0 + 3.0, n)
                dash = [a + (b - a) * t0 / n, a + (b - a) * t1 / n]
                draw.line(px(dash), fill=VIEW_COLOURS["marking"], width=1)
    return np.asarray(img), left, top


def _y_window(y: float, lo: float, hi: float, half: float, margin: float = 2.0) -> tuple[float, float]:
    """The y range [m] of the top-down view: 2 * half wide around the ego's y, shifted to stay within the
    road's extent [lo, hi] (plus a margin) where it can, so that an ego near the edge keeps the road in
    view."""
    top = min(y + half, hi + margin)
    bottom = min(max(top - 2 * half, lo - margin), y - 3.0)  # the ego stays 3 m inside the view
    return bottom, bottom + 2 * half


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


class _Layout:
    """Where everything sits in a frame [px]."""

    H, W = FRAME_SIZE
    view = (44, 56, 948, 289)  # left, top, right, bottom of the top-down view
    raster_top = 322
    legend_top = 430

    @property
    def view_w(self) -> int:
        return self.view[2] - self.view[0]

    @property
    def view_h(self) -> int:
        return self.view[3] - self.view[1]

    @property
    def raster_left(self) -> int:
        return self.view[0] + (self.view_w - DEFAULT_SPEC.rows * RASTER_SCALE) // 2


class _Renderer:
    """Draws the frames of one trace: the static parts once (`static`), then `frame(k)`."""

    def __init__(self, trace, world, title: str = "", result=None):
        from PIL import Image, ImageDraw

        if not trace.rasters:
            raise ValueError("the episode recorded no frames (EpisodeConfig.record_frames was off?)")
        self.trace, self.result, self.lay = trace, result, _Layout()
        self.road, self.road_left, self.road_top = _road_image(world.roadmap)
        drivable = np.concatenate([np.asarray(p, float) for p in world.roadmap.drivable])
        self.y_lo, self.y_hi = float(drivable[:, 1].min()), float(drivable[:, 1].max())
        n = len(trace.rasters)
        self.takeover = n - result.steps if result is not None and 0 < result.steps <= n else None
        centres = np.array([np.asarray(b[0], float) for b in trace.ego_boxes])
        speed = np.hypot(*np.diff(centres, axis=0).T) / DT if n > 1 else np.zeros(0)
        self.speed = np.concatenate([speed[:1], speed]) if n > 1 else np.zeros(1)
        names: dict[str, set[str]] = {}
        for labels in trace.labels:
            for lab in set(labels):
                names.setdefault(controller_kind(lab), set()).add(_short(lab))
        self.order = [k for k in CONTROLLER_COLOURS if k == "ego" or k in names]
        ego_name = result.controller if result is not None else ""
        self.legend_text = {k: KIND_NAMES[k] + (f" ({', '.join(sorted(names[k]))})" if k in (
            "policy", "planner", "controller") else "") for k in self.order}
        if ego_name:
            self.legend_text["ego"] = f"ego ({ego_name})"
        self.ego_name = ego_name
        img = Image.new("RGB", (self.lay.W, self.lay.H), VIEW_COLOURS["paper"])
        d = ImageDraw.Draw(img)
        if result is not None:
            headline, details, small = episode_heading(result, title)
        else:
            headline, details, small = title, "", ""
        d.text((10, 6), _fit(headline, _font(16, True), self.lay.W - 20), font=_font(16, True),
               fill=VIEW_COLOURS["text"])
        d.text((10, 30), _fit(details, _font(13), self.lay.W - 20), font=_font(13), fill=VIEW_COLOURS["text"])
        d.text((8, self.lay.view[1] - 2), "y [m]", font=_font(11), fill=VIEW_COLOURS["text"], anchor="lb")
        d.text((self.lay.view[2], self.lay.view[3] + 3), "x [m]", font=_font(11), fill=VIEW_COLOURS["text"],
               anchor="ra")
        self._static_raster_key(d)
        self._static_legend(d)
        if small:
            d.text((self.lay.W - 6, self.lay.H - 4), small, font=_font(10), fill=VIEW_COLOURS["small"],
                   anchor="rd")
        self.static = img

    def _static_raster_key(self, d) -> None:
        lay, spec = self.lay, DEFAULT_SPEC
        x0 = lay.raster_left
        d.text((x0 + spec.rows * RASTER_SCALE // 2, lay.raster_top - 4),
               f"the ego's raster, what its controller sees: {spec.rows} x {spec.cols} px, "
               f"{spec.length:.0f} x {spec.width:.0f} m (the dashed box), ahead \u2192",
               font=_font(12), fill=VIEW_COLOURS["text"], anchor="md")
        kx, ky = 12, lay.raster_top
        d.text((kx, ky), "raster channels:", font=_font(12, True), fill=VIEW_COLOURS["text"])
        for i, (name, colour) in enumerate(CHANNELS):
            y = ky + 20 + 19 * i
            d.rectangle((kx, y, kx + 14, y + 12), fill=colour, outline=VIEW_COLOURS["outline"])
            d.text((kx + 20, y + 6), f"{i} {name}", font=_font(13), fill=VIEW_COLOURS["text"], anchor="lm")

    def _static_legend(self, d) -> None:
        """Swatches and names of the kinds present; each name leaves room for its count (`count_at`)."""
        lay = self.lay
        d.text((12, lay.legend_top), "colour = who drives (cars on the road now):", font=_font(12, True),
               fill=VIEW_COLOURS["text"])
        font, x, y = _font(13), 12, lay.legend_top + 19
        room = font.getlength(": 000")
        self.count_at: dict[str, tuple[float, float]] = {}
        for k in self.order:
            text = self.legend_text[k]
            w = 22 + font.getlength(text) + (room if k != "ego" else 0) + 16
            if x + w > lay.W - 8 and x > 12:
                x, y = 12, y + 19
            d.rectangle((x, y, x + 16, y + 12), fill=CONTROLLER_COLOURS[k], outline=VIEW_COLOURS["outline"])
            d.text((x + 22, y + 6), text, font=font, fill=VIEW_COLOURS["text"], anchor="lm")
            self.count_at[k] = (x + 22 + font.getlength(text), y + 6)
            x += w

    def steps(self, every: int) -> list[int]:
        """The recorded steps drawn: every `every`-th, the last one always the episode's last step."""
        steps = list(range(0, len(self.trace.rasters), max(1, every)))
        steps[-1] = len(self.trace.rasters) - 1
        return steps

    def frame(self, k: int, last: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 RGB of recorded step k; last: with the outcome banner."""
        from PIL import Image, ImageDraw

        tr, lay, s = self.trace, self.lay, PX_PER_M
        img = self.static.copy()
        ec, eh, el, ew = tr.ego_boxes[k]
        ec, eh = np.asarray(ec, float), np.asarray(eh, float)
        # The view: integer pixel offsets into the road image, so that nothing jitters.
        x_left = float(ec[0]) - lay.view_w / (2 * s)
        y_bottom, y_top = _y_window(float(ec[1]), self.y_lo, self.y_hi, lay.view_h / (2 * s))
        c0 = int(round((x_left - self.road_left) * s))
        r0 = int(round((self.road_top - y_top) * s))
        view = np.full((lay.view_h, lay.view_w, 3), VIEW_COLOURS["paper"], np.uint8)
        rr0, cc0 = max(r0, 0), max(c0, 0)
        rr1, cc1 = min(r0 + lay.view_h, self.road.shape[0]), min(c0 + lay.view_w, self.road.shape[1])
        if rr1 > rr0 and cc1 > cc0:
            view[rr0 - r0:rr1 - r0, cc0 - c0:cc1 - c0] = self.road[rr0:rr1, cc0:cc1]
        view_img = Image.fromarray(view)
        ox = -c0 - self.road_left * s  # view column of x = 0 [px]
        oy = -r0 + self.road_top * s  # view row of y = 0 [px]

        def px(q: np.ndarray) -> list[tuple[float, float]]:
            return [(ox + x * s, oy - y * s) for x, y in q]

        dv = ImageDraw.Draw(view_img)  # drawing on the view alone clips at its edges
        centre, heading, length, width = tr.boxes[k]
        labels = tr.labels[k] if k < len(tr.labels) else ("?",) * len(centre)
        kinds = [controller_kind(lab) for lab in labels]
        if len(centre):
            near = np.flatnonzero(np.abs(np.asarray(centre)[:, 0] - ec[0]) < lay.view_w / (2 * s) + 8.0)
            corners = box_corners(*(np.asarray(v)[near] for v in (centre, heading, length, width)))
            for i, q in zip(near.tolist(), corners, strict=True):
                dv.polygon(px(q), fill=CONTROLLER_COLOURS[kinds[i]], outline=VIEW_COLOURS["outline"])
        dv.polygon(px(box_corners(ec[None], eh[None], el, ew)[0]), fill=CONTROLLER_COLOURS["ego"],
                   outline=VIEW_COLOURS["outline"])
        foot = px(box_corners(ec[None], eh[None], DEFAULT_SPEC.length, DEFAULT_SPEC.width)[0])
        for a, b in zip(foot, foot[1:] + foot[:1], strict=True):
            _dashed(dv, a, b, VIEW_COLOURS["footprint"])
        if last and self.result is not None:
            ring = 3.5 * s
            ex, ey = px(ec[None])[0]
            dv.ellipse((ex - ring, ey - ring, ex + ring, ey + ring), outline=outcome_banner(self.result)[1],
                       width=3)
        img.paste(view_img, (lay.view[0], lay.view[1]))
        d = ImageDraw.Draw(img)
        ox, oy = ox + lay.view[0], oy + lay.view[1]  # frame column of x = 0, row of y = 0 [px]
        clip = (lay.view[0] - 1, lay.view[1] - 1, lay.view[2], lay.view[3])
        d.rectangle(clip, outline=VIEW_COLOURS["marking"])
        self._ticks(d, ox, oy, x_left, y_bottom, y_top)
        rl, rt = lay.raster_left, lay.raster_top
        img.paste(Image.fromarray(raster_to_view(tr.rasters[k])), (rl, rt))
        self._status(d, k, last)
        count = Counter(kinds)
        for kind, at in self.count_at.items():
            if kind != "ego":
                d.text(at, f": {count.get(kind, 0)}", font=_font(13), fill=VIEW_COLOURS["text"], anchor="lm")
        if last and self.result is not None:
            text, colour = outcome_banner(self.result)
            font = next(f for f in map(lambda px: _font(px, True), (20, 18, 16, 14, 12))
                        if f.getlength(text) + 24 <= lay.view_w - 20 or f.size == 12)
            ego_row = oy - float(ec[1]) * s
            high = ego_row < (lay.view[1] + lay.view[3]) / 2  # the banner goes where the ego is not
            cx, cy = (lay.view[0] + lay.view[2]) / 2, lay.view[3] - 24 if high else lay.view[1] + 24
            w = font.getlength(text) / 2 + 12
            d.rectangle((cx - w, cy - 17, cx + w, cy + 17), fill=colour, outline=VIEW_COLOURS["text"])
            ink = VIEW_COLOURS["text"] if self.result.outcome == "timeout" else VIEW_COLOURS["paper"]
            d.text((cx, cy), text, font=font, fill=ink, anchor="mm")
        return np.asarray(img)

    def _ticks(self, d, ox: float, oy: float, x_left: float, y_bottom: float, y_top: float) -> None:
        lay, s, font, ink = self.lay, PX_PER_M, _font(11), VIEW_COLOURS["text"]
        x_right = x_left + lay.view_w / s
        for x in np.arange(np.ceil(x_left / 20) * 20, x_right, 20.0):
            c = ox + x * s
            if c > lay.view[2] - 45:
                continue  # where "x [m]" is
            d.line((c, lay.view[3], c, lay.view[3] + 4), fill=ink)
            d.text((c, lay.view[3] + 5), f"{x:.0f}", font=font, fill=ink, anchor="ma")
        for y in np.arange(np.ceil(y_bottom / 10) * 10, y_top + 1e-9, 10.0):
            r = oy - y * s
            d.line((lay.view[0] - 4, r, lay.view[0], r), fill=ink)
            d.text((lay.view[0] - 6, r), f"{y:.0f}", font=font, fill=ink, anchor="rm")

    def _status(self, d, k: int, last: bool) -> None:
        """The clock, the ego's speed and who drives it, right of the raster."""
        lay = self.lay
        x = lay.raster_left + 117 * RASTER_SCALE + 16
        y = lay.raster_top
        d.text((x, y), f"t = {k * DT:.1f} s", font=_font(17, True), fill=VIEW_COLOURS["text"])
        ec = np.asarray(self.trace.ego_boxes[k][0], float)
        d.text((x, y + 26), f"ego {self.speed[min(k, len(self.speed) - 1)]:.1f} m/s at x = {ec[0]:.0f} m",
               font=_font(13), fill=VIEW_COLOURS["text"])
        if self.takeover is not None:
            who = (f"driven by {self.ego_name}" if k >= self.takeover else
                   f"on its log until {self.takeover * DT:.1f} s")
            d.text((x, y + 46), f"ego {who}", font=_font(13), fill=VIEW_COLOURS["text"])
        if last and self.result is not None:
            d.text((x, y + 66), f"outcome: {self.result.outcome.replace('_', '-')}", font=_font(13, True),
                   fill=outcome_banner(self.result)[1])


def _fit(text: str, font, width: float) -> str:
    """text, cut with an ellipsis to `width` px."""
    if font.getlength(text) <= width:
        return text
    while text and font.getlength(text + "\u2026") > width:
        text = text[:-1]
    return text + "\u2026"


def _dashed(d, a, b, colour, on: float = 6.0, off: float = 5.0) -> None:
    """A dashed line from a to b (pixels)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = float(np.hypot(*(b - a)))
    for t0 in np.arange(0.0, n, on + off):
        p, q = a + (b - a) * t0 / n, a + (b - a) * min(t0 + on, n) / n
        d.line((*p, *q), fill=colour, width=1)


def iter_frames(trace, world, title: str = "", every: int = 1, result=None,
                progress: bool = False) -> Iterator[np.ndarray]:
    """The video's frames, one at a time: (H, W, 3) uint8 RGB images (FRAME_SIZE) of every `every`-th
    recorded step of an episode (`cosim.runtime.episode.EpisodeTrace`), the last one always its last step
    (with the outcome when `result`, its `EpisodeResult`, is given).  progress: a tqdm bar over the
    frames on stderr."""
    r = _Renderer(trace, world, title=title, result=result)
    steps = r.steps(every)
    it = steps
    if progress:
        from tqdm import tqdm

        it = tqdm(steps, desc="video frames", unit="frame", file=sys.stderr, leave=False, mininterval=0.5)
    for k in it:
        yield r.frame(k, last=k == steps[-1])


def render_frames(trace, world, title: str = "", every: int = 1, result=None,
                  progress: bool = False) -> list[np.ndarray]:
    """`iter_frames` as a list (for tests and notebooks; a long episode's frames take memory)."""
    return list(iter_frames(trace, world, title=title, every=every, result=result, progress=progress))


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
