"""Distinct places and the nearest-frame placement: orderings over the map's own poses."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np

from model.recognition.interfaces import KeyframeSource, Match
from model.rerank import distinct_places, nearest_agreeing

T = TypeVar("T")


def distinct_first(source: KeyframeSource, items: Sequence[T], keyframe_ids: list[int],
                   separation_m: float) -> list[T]:
    """``items`` (ranked best first, one per keyframe id) with distinct places first
    (``model.rerank.distinct_places`` over the keyframes' positions); unchanged when the separation is 0."""
    if separation_m <= 0 or len(items) < 2:
        return list(items)
    positions = source.planar_poses(keyframe_ids)[:, :3, 3]
    return [items[i] for i in distinct_places(positions, separation_m)]


class NearestPlacement:
    """The top spot goes to ``model.rerank.nearest_agreeing``'s candidate: of those whose BEV registrations
    place the query within ``tolerance_m`` of where the best one's does (and turn it to within
    ``heading_tolerance_deg`` of the best one's heading), the one whose keyframe stands nearest there; the
    two swap places. Only the registered hits take part (``bev_candidates`` may leave some out); unchanged
    when the tolerance is 0 or the best hit was not registered. Why: BEV scores a street alike from every
    frame within its reach, so the best-scored frame is often metres farther from the query than another
    frame of the same street."""

    def __init__(self, tolerance_m: float, heading_tolerance_deg: float | None) -> None:
        self.tolerance_m = tolerance_m
        self.heading_tolerance_deg = heading_tolerance_deg

    def __call__(self, source: KeyframeSource, matches: list[Match]) -> list[Match]:
        from model.bev import placed_query_heading_deg, placed_query_xy

        registered = [i for i, m in enumerate(matches) if m.bev_offset_m is not None]
        if self.tolerance_m <= 0 or len(registered) < 2 or registered[0] != 0:
            return matches
        taking_part = [matches[i] for i in registered]
        poses = source.planar_poses([m.keyframe_id for m in taking_part])
        placed = placed_query_xy(poses, np.array([m.bev_offset_m for m in taking_part]))
        headings = None
        if self.heading_tolerance_deg is not None:
            yaws = np.array([m.bev_yaw_deg for m in taking_part], dtype=float)
            headings = placed_query_heading_deg(poses, yaws)
        chosen = registered[nearest_agreeing(0, poses[:, :2, 3], placed, self.tolerance_m, headings,
                                             self.heading_tolerance_deg)]
        if chosen == 0:
            return matches
        out = list(matches)
        out[0], out[chosen] = out[chosen], out[0]
        return out
