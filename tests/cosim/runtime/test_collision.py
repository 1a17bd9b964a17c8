import math

import numpy as np
import pytest

from cosim.runtime import collision

EGO = dict(ego_centre=np.array([0.0, 0.0]), ego_heading=np.array([1.0, 0.0]), ego_length=4.5, ego_width=1.8)


def _hit(centre, heading=(1.0, 0.0), length=4.5, width=1.8, tolerance=0.0):
    return collision.overlaps(**EGO, centres=np.array([centre], dtype=float),
                              headings=np.array([heading], dtype=float), lengths=np.array([length]),
                              widths=np.array([width]), tolerance=tolerance)[0]


@pytest.mark.parametrize("centre,expected", [
    ((4.4, 0.0), True),    # 0.1 m overlap ahead
    ((4.6, 0.0), False),   # 0.1 m gap ahead
    ((-4.4, 0.5), True),   # behind, offset
    ((0.0, 1.7), True),    # side by side, 0.1 m overlap
    ((0.0, 1.9), False),   # side by side, 0.1 m apart
])
def test_axis_aligned_cases(centre, expected):
    assert _hit(centre) == expected


def test_rotated_box_in_the_corner_gap_does_not_collide():
    # A car rotated 45 deg near the ego's front-left corner: the AABBs overlap, the boxes do not.
    h = (math.cos(math.pi / 4), math.sin(math.pi / 4))
    assert not _hit((3.9, 2.6), heading=h, length=4.0, width=1.0)
    assert _hit((3.0, 1.6), heading=h, length=4.0, width=1.0)


def test_tolerance_ignores_grazing_contact():
    assert _hit((4.45, 0.0))
    assert not _hit((4.45, 0.0), tolerance=0.1)


@pytest.mark.parametrize(
    "centre,kind", [((4.0, 0.3), "ahead"), ((-4.0, -0.3), "behind"), ((1.0, 1.7), "side")]
)
def test_classification(centre, kind):
    assert collision.classify(EGO["ego_centre"], EGO["ego_heading"], 4.5, np.array(centre)) == kind


def test_classification_follows_the_ego_heading():
    # Ego facing +y: a car at +y is ahead of it.
    assert collision.classify(np.zeros(2), np.array([0.0, 1.0]), 4.5, np.array([0.2, 4.0])) == "ahead"


def test_corners():
    c = collision.box_corners(np.array([[1.0, 2.0]]), np.array([[0.0, 1.0]]), 4.0, 2.0)[0]
    assert np.allclose(sorted(map(tuple, c)), sorted([(0.0, 4.0), (2.0, 4.0), (2.0, 0.0), (0.0, 0.0)]))
