"""Episode pictures: raster colours and a GIF of a short episode."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np

from cosim.controller_factory import build_controller
from cosim.episode import Episode, EpisodeConfig
from cosim.results import EpisodeKey
from cosim.video import CONTROLLER_COLOURS, controller_kind, raster_to_rgb, render_frames, write_episode_video


def test_raster_colours():
    r = np.zeros((4, 117, 24), np.uint8)
    r[0, 0, 0] = 255  # lane -> red
    r[1, 1, 1] = 255  # vehicle -> green
    r[3, 58, 12] = 255  # ego -> white
    img = raster_to_rgb(r, scale=1)
    assert img.shape == (117, 24, 3)
    assert tuple(img[0, 0]) == (255, 0, 0) and tuple(img[1, 1]) == (0, 255, 0)
    assert tuple(img[58, 12]) == (255, 255, 255)


def test_episode_gif(world, tmp_path):
    slot = "0500-0515"
    vid = world.pick_vehicles(slot, 1)[0]
    key = EpisodeKey(slot, vid, "idm", "replay", 0, int(world.log(slot).track(vid).frames[0]))
    ep = Episode(world, key, build_controller(key, world), EpisodeConfig(max_steps=10, record_frames=True))
    ep.run()
    out = write_episode_video(ep.trace, world, tmp_path / "ep.gif", title=key.id(), every=3)
    frames = imageio.mimread(out)
    assert len(frames) == len(range(0, len(ep.trace.rasters), 3)) and frames[0].ndim == 3


def test_controller_kinds():
    from cosim.episode import LOG_CONTEXT

    assert controller_kind("replay") == "replay" and controller_kind("sumo") == "sumo"
    assert controller_kind("cfm-km-pl@cfm-km-pl-cpu-s1#05efc9b68d38") == "policy"
    assert controller_kind("cfm-pl@/tmp/x/pol#0123456789ab" + LOG_CONTEXT) == "policy-log"
    assert controller_kind("dfm-km-mpc") == "planner" and controller_kind("idm") == "controller"
    assert controller_kind("?") == "other"


def _colour_centroid(frame: np.ndarray, kind: str) -> tuple[float, int]:
    """Mean column and count of the pixels of exactly `kind`'s colour."""
    mask = np.all(frame == np.array(CONTROLLER_COLOURS[kind], np.uint8), axis=-1)
    return (float(np.nonzero(mask)[1].mean()) if mask.any() else float("nan")), int(mask.sum())


def test_frames_colour_each_car_by_its_driver(world):
    """Four cars in a row, left to right: learned, replayed, SUMO-driven, learned on its log; the ego in
    the middle.  Each is drawn in its kind's colour, where it is."""
    from cosim.episode import LOG_CONTEXT, EpisodeTrace

    y = float(np.mean([m.points[:, 1].mean() for m in world.roadmap.markings]))
    x0 = 200.0
    xs = np.array([x0 - 40, x0 - 20, x0 + 20, x0 + 40])
    centre = np.stack([xs, np.full(4, y)], 1)
    heading = np.tile([1.0, 0.0], (4, 1))
    trace = EpisodeTrace()
    trace.rasters.append(np.zeros((4, 117, 24), np.uint8))
    trace.boxes.append((centre, heading, np.full(4, 5.0), np.full(4, 2.0)))
    trace.ego_boxes.append((np.array([x0, y]), np.array([1.0, 0.0]), 5.0, 2.0))
    pol = "cfm-km-pl@cfm-km-pl-cpu-s1#05efc9b68d38"
    trace.labels.append((pol, "replay", "sumo", pol + LOG_CONTEXT))
    (frame,) = render_frames(trace, world)
    for kind in ("policy", "replay", "ego", "sumo", "policy-log"):
        _, n = _colour_centroid(frame, kind)
        assert n > 20, (kind, n)  # the box (and the legend's patch, which sits below the road)
    road = frame[: int(0.7 * frame.shape[0])]  # the top-down view, without the legend
    found = [_colour_centroid(road, k) for k in ("policy", "replay", "ego", "sumo", "policy-log")]
    assert all(n > 20 for _, n in found), found  # every car drawn in its colour (no legend up here)
    order = [col for col, _ in found]
    assert order == sorted(order), order  # each colour where its car is


def test_interactive_episode_labels(world):
    """Per-step labels of a mixed episode: aligned with the boxes, each vehicle labelled by the provider
    the mix gave it, controlled vehicles on their log for their first CONTEXT frames, then driven."""
    from cosim.episode import LOG_CONTEXT
    from cosim.traffic.base import TrafficMix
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
    n_policy_like = _colour_centroid(frames[-1], "controller")[1]
    assert n_policy_like > 0  # the IDM-driven cars are drawn in the controller colour
