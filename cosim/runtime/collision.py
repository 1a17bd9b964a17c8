"""Oriented-box overlap between the ego and other vehicles, and what kind of crash it is.

Boxes are (centre (2,), unit heading (2,), length, width) in the world frame [m].  The test is the
separating-axis theorem on the four edge normals; it is exact for rectangles.  A crash is classified in
the ego's frame by where the other vehicle's centre lies: beyond the ego's front edge -> "ahead",
beyond its rear edge -> "behind", otherwise "side" (a swipe or a cut-in).  SUMO's own collision list is
logged beside it as a cross-check; this test decides.
"""

from __future__ import annotations

import numpy as np

KINDS = ("ahead", "behind", "side")


def box_corners(centre: np.ndarray, heading: np.ndarray, length, width) -> np.ndarray:
    """Corners of boxes: centre (n,2), heading (n,2), length (n,), width (n,) -> (n, 4, 2) [m]."""
    centre = np.atleast_2d(centre)
    heading = np.atleast_2d(heading)
    half_l = 0.5 * np.asarray(length, dtype=float).reshape(-1, 1)
    half_w = 0.5 * np.asarray(width, dtype=float).reshape(-1, 1)
    fwd = heading * half_l
    left = np.stack([-heading[:, 1], heading[:, 0]], axis=1) * half_w
    return np.stack([centre + fwd + left, centre + fwd - left, centre - fwd - left, centre - fwd + left], 1)


def overlaps(ego_centre, ego_heading, ego_length, ego_width, centres, headings, lengths, widths,
             tolerance: float = 0.0) -> np.ndarray:
    """Which of n boxes overlap the ego box by more than `tolerance` metres on every axis.  -> (n,) bool."""
    n = len(centres)
    if n == 0:
        return np.zeros(0, dtype=bool)
    ego = box_corners(np.asarray(ego_centre)[None], np.asarray(ego_heading)[None], ego_length, ego_width)[0]
    others = box_corners(centres, headings, lengths, widths)  # (n, 4, 2)
    eh = np.asarray(ego_heading, dtype=float)
    axes = np.concatenate(
        [
            np.broadcast_to(np.stack([eh, [-eh[1], eh[0]]]), (n, 2, 2)),
            np.stack([headings, np.stack([-headings[:, 1], headings[:, 0]], 1)], 1),
        ],
        axis=1,
    )  # (n, 4 axes, 2)
    p_ego = np.einsum("nak,ck->nac", axes, ego)  # (n, 4, 4 corners)
    p_oth = np.einsum("nak,nck->nac", axes, others)
    overlap = np.minimum(p_ego.max(-1), p_oth.max(-1)) - np.maximum(p_ego.min(-1), p_oth.min(-1))
    return (overlap > tolerance).all(axis=1)


def classify(ego_centre, ego_heading, ego_length, other_centre) -> str:
    """"ahead", "behind" or "side" for an overlapping vehicle, from its centre in the ego's frame."""
    d = np.asarray(other_centre, dtype=float) - np.asarray(ego_centre, dtype=float)
    forward = float(d @ np.asarray(ego_heading, dtype=float))
    if forward >= 0.5 * ego_length:
        return "ahead"
    if forward <= -0.5 * ego_length:
        return "behind"
    return "side"


def overlaps_pairs(ca, ha, la, wa, cb, hb, lb, wb, tolerance: float = 0.0) -> np.ndarray:
    """Pairwise version of `overlaps`: box a[p] against box b[p] for p pairs.

    centres (p, 2) [m], unit headings (p, 2), lengths and widths (p,) [m] -> (p,) bool."""
    p = len(ca)
    if p == 0:
        return np.zeros(0, dtype=bool)
    ha, hb = np.asarray(ha, dtype=float), np.asarray(hb, dtype=float)
    a = box_corners(ca, ha, la, wa)  # (p, 4, 2)
    b = box_corners(cb, hb, lb, wb)
    axes = np.stack([ha, np.stack([-ha[:, 1], ha[:, 0]], 1), hb, np.stack([-hb[:, 1], hb[:, 0]], 1)], 1)
    pa = np.einsum("pak,pck->pac", axes, a)  # (p, 4 axes, 4 corners)
    pb = np.einsum("pak,pck->pac", axes, b)
    overlap = np.minimum(pa.max(-1), pb.max(-1)) - np.maximum(pa.min(-1), pb.min(-1))
    return (overlap > tolerance).all(axis=1)


def classify_many(centre, heading, length, other_centre) -> list[str]:
    """`classify` for p pairs: centres (p, 2), headings (p, 2), lengths (p,), other centres (p, 2)."""
    d = np.asarray(other_centre, dtype=float) - np.asarray(centre, dtype=float)
    forward = np.einsum("pk,pk->p", d, np.asarray(heading, dtype=float))
    half = 0.5 * np.asarray(length, dtype=float)
    return np.where(forward >= half, "ahead", np.where(forward <= -half, "behind", "side")).tolist()


def pixel_collisions(ego_centre, ego_heading, ego_length, ego_width, ego_speed, centres, headings, lengths,
                     widths) -> np.ndarray:
    """The reference's pixel collision (protocols 'ppuu' and 'v', `cosim.runtime.protocols`): which of n boxes
    reach into the region where PPUU's proximity mask exceeds the 0.99 threshold, the ego footprint shrunk
    by alpha = 1 m in length and width (0.5 m on every side) and grown by the 1 % of the mask's ramp that
    stays above the threshold (longitudinally 0.01 (1.5 s |v| + 1 m); laterally 0.01 (W + alpha) / 2, the
    ramp running to one car width from the centre line).  This is the limit of the reference's raster
    test (ref. §2 A `count_collisions`, §4) for fully covered pixels; a car overlapping the ego by a
    sliver (< ~0.5 m) is no collision.  ego_speed [m/s]; the rest as in `overlaps`.  -> (n,) bool."""
    from cosim.runtime.protocols import PIXEL_ALPHA, PIXEL_THRESHOLD, SAFE_MARGIN, SAFE_TIME

    slack = 1.0 - PIXEL_THRESHOLD
    safe = SAFE_TIME * abs(float(ego_speed)) + SAFE_MARGIN
    length = max(float(ego_length) - PIXEL_ALPHA, 0.0) + 2 * slack * safe
    width = max(float(ego_width) - PIXEL_ALPHA, 0.0) + slack * (float(ego_width) + PIXEL_ALPHA)
    return overlaps(ego_centre, ego_heading, length, width, centres, headings, lengths, widths)


def ahead_collisions(ego_rear, ego_length, ego_width, rears, lengths, widths) -> np.ndarray:
    """V's geometric collision with a car ahead (protocol 'v', ref. §2 V `count_collisions`): the other
    car's rear is ahead of the ego's, the two overlap by more than AHEAD_OVERLAP (1 m) along x, and
    |dy| + 1 m < (w_ego + w_other) / 2 across; positions are rear centres (n, 2) [m] in the world frame
    (the reference tests along the road's axes, not the cars' headings).  -> (n,) bool."""
    from cosim.runtime.protocols import AHEAD_OVERLAP

    rears = np.atleast_2d(np.asarray(rears, dtype=float))
    if len(rears) == 0:
        return np.zeros(0, dtype=bool)
    ego_rear = np.asarray(ego_rear, dtype=float)
    lengths, widths = np.asarray(lengths, dtype=float), np.asarray(widths, dtype=float)
    ahead = rears[:, 0] > ego_rear[0]
    overlap_x = np.minimum(ego_rear[0] + ego_length, rears[:, 0] + lengths) - np.maximum(ego_rear[0],
                                                                                         rears[:, 0])
    lateral = np.abs(rears[:, 1] - ego_rear[1]) + AHEAD_OVERLAP < 0.5 * (ego_width + widths)
    return ahead & (overlap_x > AHEAD_OVERLAP) & lateral
