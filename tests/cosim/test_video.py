"""Episode pictures: raster colours and a GIF of a short episode."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np

from cosim.controller_factory import build_controller
from cosim.episode import Episode, EpisodeConfig
from cosim.results import EpisodeKey
from cosim.video import raster_to_rgb, write_episode_video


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
