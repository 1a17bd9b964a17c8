"""Episode pictures: raster colours and orientation, titles and outcomes, a GIF (and an MP4 where the
`video` extra is installed) of a short episode, every car in its driver's colour."""

from __future__ import annotations

from types import SimpleNamespace

import imageio.v2 as imageio
import numpy as np
import pytest

from cosim.errors import InputError
from cosim.eval import video, video_captions, video_frames
from cosim.eval.video import write_episode_video
from cosim.eval.video_captions import CONTROLLER_COLOURS, OUTCOME_COLOURS, controller_kind
from cosim.eval.video_frames import raster_to_view, render_frames
from cosim.runtime.controller_factory import build_controller
from cosim.runtime.episode import LOG_CONTEXT, Episode, EpisodeConfig, EpisodeTrace
from cosim.runtime.results import EpisodeKey
from cosim.sim.render import raster_to_rgb
from ppuu.raster_spec import DEFAULT_SPEC

POLICY = "cfm-km-pl@cfm-km-pl-cpu-s1#05efc9b68d38"


def test_raster_colours():
    r = np.zeros((4, 117, 24), np.uint8)
    r[0, 0, 0] = 255  # lane -> red
    r[1, 1, 1] = 255  # vehicle -> green
    r[3, 58, 12] = 255  # ego -> white
    img = raster_to_rgb(r, scale=1)
    assert img.shape == (117, 24, 3)
    assert tuple(img[0, 0]) == (255, 0, 0) and tuple(img[1, 1]) == (0, 255, 0)
    assert tuple(img[58, 12]) == (255, 255, 255)


def test_raster_turned_to_the_view():
    """The raster's rows run along the heading (row 0 ahead), its columns across (column 0 on the left);
    in the view the ego drives to the right with its left up: ahead-left goes to the top right."""
    r = np.zeros((4, 117, 24), np.uint8)
    r[0, 0, 0] = 255  # ahead, left: red
    r[1, 116, 23] = 255  # behind, right: green
    img = raster_to_view(r, scale=1)
    assert img.shape == (24, 117, 3)
    assert tuple(img[0, 116]) == (255, 0, 0) and tuple(img[23, 0]) == (0, 255, 0)
    assert raster_to_view(r).shape == (24 * video_frames.RASTER_SCALE, 117 * video_frames.RASTER_SCALE, 3)
    # The raster under the view is at the view's scale.
    assert video_frames.PX_PER_M * DEFAULT_SPEC.pixel == pytest.approx(video_frames.RASTER_SCALE)


def test_controller_kinds():
    from ppuu.control.catalog import CATALOG, KINDS

    assert set(video_captions.CATALOG_KINDS) == set(KINDS)  # every kind of the catalog has a colour class
    assert controller_kind("replay") == "replay" and controller_kind("sumo") == "sumo"
    assert controller_kind(POLICY) == "policy"
    assert controller_kind("cfm-pl@/tmp/x/pol#0123456789ab" + LOG_CONTEXT) == "policy-log"
    assert controller_kind("idm") == "controller" and controller_kind("?") == "other"
    for name, entry in CATALOG.items():  # read from the catalog: dfm-km-mpc-fast is a planner
        assert controller_kind(name) == video_captions.CATALOG_KINDS[entry.kind], name
    assert controller_kind("dfm-km-mpc-fast") == "planner"


def _result(**kw):
    """An EpisodeResult-like record (what the title and the banner read)."""
    base = dict(slot="0500-0515", vehicle_id=31, controller="dfm-km-mpc", seed=3, protocol="strict",
                traffic=f"replay:0.2,sumo:0.2,{POLICY}:0.6", predictor="constant-velocity", options="",
                sumo="", checkpoint="", code_version="abc1234", outcome="collision", collision="ahead",
                collision_with="1234", distance_m=96.4, time_s=4.3, steps=43, error="")
    return SimpleNamespace(**{**base, **kw})


def test_title_names_the_episode_without_hashes():
    headline, details, small = video_captions.episode_heading(_result())
    assert "#" not in headline + details
    for part in ("dfm-km-mpc", "vehicle 31", "cfm-km-pl 60 %", "SUMO 20 %", "replayed 20 %"):
        assert part in headline, (part, headline)
    for part in ("slot 0500-0515", "seed 3", "constant-velocity"):
        assert part in details, (part, details)
    assert "05efc9b68d38" in small  # the hashes in small print only
    headline, details, _ = video_captions.episode_heading(_result(traffic="scenario"), title="stress test")
    assert headline == "stress test" and "controller dfm-km-mpc" in details and "scenario" not in details


def test_outcome_banners():
    text, colour = video_captions.outcome_banner(_result())
    assert text.startswith("COLLISION (ahead) with vehicle 1234") and colour == OUTCOME_COLOURS["collision"]
    assert video_captions.outcome_banner(_result(outcome="success"))[0].startswith("SUCCESS: 96 m in 4.3 s")
    assert video_captions.outcome_banner(_result(outcome="off_road"))[0].startswith("OFF-ROAD")
    assert video_captions.outcome_banner(_result(outcome="timeout"))[0].startswith("TIMEOUT")


def _count(frame: np.ndarray, colour) -> int:
    return int(np.all(np.asarray(frame)[..., :3] == np.array(colour, np.uint8), axis=-1).sum())


@pytest.fixture(scope="module")
def short_episode(world):
    """A 10-step IDM episode in replayed traffic (a timeout), frames recorded."""
    slot = "0500-0515"
    vid = world.pick_vehicles(slot, 1)[0]
    key = EpisodeKey(slot, vid, "idm", "replay", 0, int(world.log(slot).track(vid).frames[0]))
    ep = Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=10, record_frames=True))
    return ep.trace, ep.run()


def test_episode_gif(world, short_episode, tmp_path):
    """Every 3rd step, the last one the episode's last; the outcome on the last frame only, held."""
    from PIL import Image

    trace, result = short_episode
    assert result.outcome == "timeout"
    out = write_episode_video(trace, world, tmp_path / "ep.gif", result=result, every=3)
    frames = imageio.mimread(out)
    n = len(range(0, len(trace.rasters), 3))
    assert len(frames) == n and frames[0].shape[:2] == video_frames.FRAME_SIZE
    banner = [_count(f, OUTCOME_COLOURS["timeout"]) for f in frames]
    assert banner[-1] > 1000 and max(banner[:-1]) == 0, banner
    for kind in ("ego", "replay"):
        assert _count(frames[-1], CONTROLLER_COLOURS[kind]) > 20, kind
    with Image.open(out) as im:
        im.seek(n - 1)
        assert im.info["duration"] == pytest.approx(300 + 1000 * video.HOLD_S, abs=10)
    last = render_frames(trace, world, result=result, every=3)[-1]
    assert np.array_equal(last, render_frames(trace, world, result=result, every=100)[-1])  # the last step


def test_episode_mp4(world, short_episode, tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="the video extra (imageio-ffmpeg) is not installed")
    trace, result = short_episode
    out = write_episode_video(trace, world, tmp_path / "ep.mp4", result=result, every=3)
    frames = imageio.mimread(out, memtest=False)
    n = len(range(0, len(trace.rasters), 3))
    assert len(frames) == n + round(video.HOLD_S * 10 / 3)
    assert frames[0].shape == (*video_frames.FRAME_SIZE, 3)


def test_video_formats_refused_before_anything_runs(monkeypatch, tmp_path, capsys, load_script):
    """.mp4 without the video extra, or an unknown suffix: one line naming what to do, exit 2, no file."""
    video.check_video_path("a.gif")
    with pytest.raises(InputError, match="expected a .gif or .mp4"):
        video.check_video_path("a.avi")
    monkeypatch.setattr(video, "has_mp4_writer", lambda: False)
    with pytest.raises(InputError, match=r"video extra.*\.\[video\]"):
        video.check_video_path("a.mp4")
    out = tmp_path / "x.mp4"
    assert load_script("run_cosim").main(["--episodes", "1", "--video", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --video") and ".[video]" in err[0], err
    assert not out.exists()


def test_frames_colour_each_car_by_its_driver(world):
    """Four cars in a row, left to right: learned, replayed, SUMO-driven, learned on its log; the ego in
    the middle.  Each is drawn in its kind's colour, where it is, and the legend names each kind."""
    y = float(np.mean([m.points[:, 1].mean() for m in world.roadmap.markings]))
    x0 = 200.0
    xs = np.array([x0 - 40, x0 - 20, x0 + 20, x0 + 40])
    centre = np.stack([xs, np.full(4, y)], 1)
    heading = np.tile([1.0, 0.0], (4, 1))
    trace = EpisodeTrace()
    trace.rasters.append(np.zeros((4, 117, 24), np.uint8))
    trace.boxes.append((centre, heading, np.full(4, 5.0), np.full(4, 2.0)))
    trace.ego_boxes.append((np.array([x0, y]), np.array([1.0, 0.0]), 5.0, 2.0))
    trace.labels.append((POLICY, "replay", "sumo", POLICY + LOG_CONTEXT))
    (frame,) = render_frames(trace, world)
    left, top, right, bottom = video_frames._Layout.view
    road = frame[top:bottom, left:right]
    found = []
    for kind in ("policy", "replay", "ego", "sumo", "policy-log"):
        mask = np.all(road == np.array(CONTROLLER_COLOURS[kind], np.uint8), axis=-1)
        assert mask.sum() > 20, kind  # every car drawn in its colour
        found.append(float(np.nonzero(mask)[1].mean()))
    assert found == sorted(found), found  # each colour where its car is
    legend = frame[video_frames._Layout.legend_top:]
    for kind in ("policy", "replay", "ego", "sumo", "policy-log"):
        assert _count(legend, CONTROLLER_COLOURS[kind]) > 20, kind  # a swatch in the legend
    assert _count(legend, CONTROLLER_COLOURS["planner"]) == 0  # none for a kind not present


def test_interactive_episode_labels(world):
    """Per-step labels of a mixed episode: aligned with the boxes, each vehicle labelled by the provider
    the mix gave it, controlled vehicles on their log for their first CONTEXT frames, then driven."""
    from cosim.sim.traffic.base import TrafficMix
    from ppuu.observation import CONTEXT

    slot = "0500-0515"
    vid = world.pick_vehicles(slot, 1)[0]
    traffic = "replay:0.5,idm:0.5"
    key = EpisodeKey(slot, vid, "idm", traffic, 0, int(world.log(slot).track(vid).frames[0]))
    ep = Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=8, record_frames=True))
    ep.run()
    tr = ep.trace
    assert len(tr.labels) == len(tr.boxes) == len(tr.rasters) > CONTEXT + 2
    assign = TrafficMix.parse(traffic, seed=0).assign([v for v in world.log(slot).tracks if v != vid])
    for k, labels in enumerate(tr.labels):
        assert len(labels) == len(tr.boxes[k][0])
        assert set(labels) <= {"replay", "idm", "idm" + LOG_CONTEXT}, set(labels)
    # Step 0: every controlled car has just entered (on its log); late steps: those on the road from
    # the start are driven by the IDM.
    assert "idm" not in tr.labels[0] and "idm" + LOG_CONTEXT in tr.labels[0]
    assert "idm" in tr.labels[-1] and "replay" in tr.labels[-1]
    n_idm = sum(1 for p in assign.values() if p == "idm")
    assert 0 < tr.labels[0].count("idm" + LOG_CONTEXT) <= n_idm
    frames = render_frames(tr, world, every=10)
    assert len(frames) == len(range(0, len(tr.rasters), 10))
    assert _count(frames[-1], CONTROLLER_COLOURS["controller"]) > 0  # the IDM-driven cars
