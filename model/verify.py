"""Verified overlap (beyond the paper): Over() of Eq. (10) under a registration's pose.

The eval calls a database frame a true match when Over() of Eq. (10) exceeds 0.3, and in the simulated towns
that holds for frames up to ~40 m away (docs/evaluation.md, "Ground truth"). Over() needs the relative pose
of the two scans; at query time the map's pose of the query is unknown, but the bird's-eye-view registration
(``model.bev.register``) estimates the relative pose of the query and each candidate (yaw, x, y). Over() of a
candidate's range image and the query's, reprojected into the candidate's frame under that estimated pose,
then says whether the two scans see the same structure where the registration puts it.

Only the raised pixels take part (``model.bev.raised_mask``: 0.5 m above each scan's ground level, as for
the grids). Flat ground looks the same from anywhere, so under a pose that is wrong Over() of whole images
stays high: on val_city seed 0 frames 148-164 m from the query (true Over() 0) scored 0.33-0.55 under their
registered poses, above the true matches 30 m away (0.12-0.45); with the ground left out they scored
0.05-0.15.

Not part of the service's order: as a term of the fused score (``verify_weight`` of
``model.recognition.config``; ``cctnet eval --set verify_weight=...``) it raised Recall@1% on some validation
towns and lowered Recall@1 on others, and failed both of its selection rules.
"""

from __future__ import annotations

import numpy as np

from model.bev import RAISED_M, BevMatch, query_to_candidate, raised_mask
from model.overlap import DEFAULT_DELTA, OverlapComputer
from model.range_image import INVALID_RANGE, LidarSpec


def raised_only(image: np.ndarray, spec: LidarSpec, raised_m: float = RAISED_M) -> np.ndarray:
    """The range image with every pixel that is not raised (``model.bev.raised_mask``) made empty."""
    image = np.asarray(image, dtype=np.float32)
    return np.where(raised_mask(image, spec, raised_m), image, np.float32(INVALID_RANGE)).astype(np.float32)


def verified_overlaps(query_image: np.ndarray, candidate_images: np.ndarray, match: BevMatch,
                      spec: LidarSpec, delta: float = DEFAULT_DELTA,
                      raised_m: float = RAISED_M) -> np.ndarray:
    """``[N]`` Over() in [0, 1] of the raised pixels of each candidate's range image ``candidate_images[i]``
    (``[N, H, W]``) and those of the query's ``query_image`` (``[H, W]``), moved into that candidate's frame
    by the pose of ``match`` (``model.bev.query_to_candidate``), with the range tolerance ``delta`` (m)."""
    candidate_images = np.asarray(candidate_images, dtype=np.float32)
    if len(candidate_images) != len(np.asarray(match.score)):
        raise ValueError(f"{len(candidate_images)} candidate images for {len(match.score)} registrations")
    if len(candidate_images):
        candidate_images = np.stack([raised_only(image, spec, raised_m) for image in candidate_images])
    return OverlapComputer(spec, delta).under_transforms(raised_only(query_image, spec, raised_m),
                                                         candidate_images, query_to_candidate(match))
