"""The frames of an episode video, drawn with numpy and PIL (`FRAME_SIZE` pixels: the road once per road
map, the title, keys and legend once per video, then per frame only what moves).  Every frame holds, top
to bottom:

- a title band: the ego's controller, the traffic mix, slot, ego vehicle and seed
  (`cosim.eval.video_captions.episode_heading`; no hashes there: the checkpoints' go to the small print
  at the bottom right);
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
- on the last frame, which is always the episode's last step (`cosim.eval.video` holds it `HOLD_S`), the
  outcome from the result record (`outcome_banner`: success, collision and where, off-road, timeout,
  ...).
"""

from __future__ import annotations

import importlib.util
import sys
from collections import Counter
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import numpy as np

from cosim.eval.video_captions import (
    CONTROLLER_COLOURS,
    KIND_NAMES,
    _short,
    controller_kind,
    episode_heading,
    outcome_banner,
)
from cosim.runtime.collision import box_corners
from cosim.sim.render import raster_to_rgb
from ppuu.kinematics import DT
from ppuu.raster_spec import DEFAULT_SPEC

CHANNELS = (("lanes", (255, 0, 0)), ("vehicles", (0, 255, 0)), ("off-road", (0, 0, 255)),
            ("ego", (255, 255, 255)))
"""The raster's channels (`ppuu.raster_spec`: 0 lane markings, 1 other vehicles, 2 off-road, 3 the ego's
footprint) and the colour each is drawn in."""

VIEW_COLOURS = {"offroad": (196, 212, 190), "road": (235, 235, 235), "marking": (89, 89, 89),
                "footprint": (60, 60, 60), "outline": (40, 40, 40), "text": (0, 0, 0),
                "small": (110, 110, 110), "paper": (255, 255, 255)}
"""RGB of the rest of a frame (the road's are `cosim.runtime.env_topdown.TOPDOWN_COLOURS`')."""

RASTER_SCALE = 4
"""Pixels of the video per raster pixel."""
FRAME_SIZE = (496, 960)
"""(rows, columns) of a frame [px]: multiples of 16, as video encoders like."""

PX_PER_M = RASTER_SCALE / DEFAULT_SPEC.pixel
"""Scale of the top-down view [px/m] (6.48): RASTER_SCALE pixels per raster pixel, so that the raster under
the view is drawn at the view's scale."""


def raster_to_view(raster: np.ndarray, scale: int = RASTER_SCALE) -> np.ndarray:
    """(4, 117, 24) uint8 raster -> (24*scale, 117*scale, 3) uint8 RGB in the top-down view's orientation
    for an ego heading along +x: ahead (raster row 0) on the right, the ego's left (column 0) at the top.
    new[j, c] = rgb[116 - c, j]."""
    return np.ascontiguousarray(raster_to_rgb(raster, 1)[::-1].transpose(1, 0, 2)).repeat(scale, 0).repeat(
        scale, 1)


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
