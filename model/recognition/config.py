"""The recogniser's one config, and its named profiles.

Every field is one knob of one stage (``model.recognition.recognizer``); the values, and why they were
chosen, are the constants of ``model.rerank`` and ``model.bev``. A profile is a named set of values:

* ``default``: the service's order as chosen on the validation towns (docs/evaluation.md): 75 descriptor
  candidates and 25 by ring key, each as distinct places, re-scored by range-image alignment over lateral
  views, the ring-key distance, the descriptor similarity and BEV registration, the nearest agreeing frame
  first, hits as distinct places 50 m apart, the best 5 verified by registration (verification.py).
* ``fast``: the descriptor's order only (column-feature yaw), distinct places over its best 75, no
  verification.
* ``thorough``: ``default`` with twice the candidates (150 + 50); not tuned, more of the same search.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from model.bev import MAX_SHIFT_M, RADIUS_M, YAW_STEPS, BevConfig
from model.rerank import (
    BEV_WEIGHT,
    CANDIDATE_SEPARATION_M,
    DESCRIPTOR_WEIGHT,
    LATERAL_OFFSETS_M,
    LATERAL_PENALTY_PER_M,
    MIN_SEPARATION_M,
    NEAREST_HEADING_TOLERANCE_DEG,
    NEAREST_TOLERANCE_M,
    RERANK_CANDIDATES,
    RING_KEY_SEPARATION_M,
    RING_KEY_WEIGHT,
    YAW_SWITCH_DEG,
    check_lateral_offsets,
)

# Verification (model/recognition/verification.py): the defaults of the verify_* / accept_* fields.
# The best 5 candidates: the top hit and the distinct places just behind it, where a true revisit ranked
# second or third still gets its pose.
VERIFY_TOP: int = 5
# Fine pass voxel (m): GICP fits a covariance per voxel's point from its neighbours, so 0.5 m voxels keep
# centimetre accuracy on walls and poles while a scan shrinks about eightfold (a val-world frame at 64 x 900:
# 43,922 points -> 5,722).
VOXEL_M: float = 0.5
# Coarse pass: 1 m voxels and 3 m correspondences reach the BEV registration's errors (2 m cells: up to a
# cell's diagonal, 2.8 m, plus the 5 deg yaw step's arc at 20 m, 1.7 m, seldom both).
COARSE_VOXEL_M: float = 1.0
COARSE_CORRESPONDENCE_M: float = 3.0
# Fine pass correspondences (m): twice the voxel, so a surface sampled at 0.5 m finds its partner.
CORRESPONDENCE_M: float = 1.0
# Gauss-Newton iterations per pass; small_gicp usually converges in 5-15 from the coarse pose.
MAX_ITERATIONS: int = 30
# A query point is overlapped when a keyframe point lies this close after registration (m): half the voxel
# of the keyframe's fine cloud plus the quantisation of the range image at 40 m (0.14 m), rounded up.
INLIER_M: float = 0.4
# Fewer raised query points than this make the overlap a ratio of a handful (a scan of open ground):
# never accepted. 50 points at 0.5 m voxels is about 12 m^2 of wall.
MIN_POINTS: int = 50
# A loop closure is a revisit: a hit whose registered planar offset puts its keyframe farther than this from
# the query (m) is never accepted, however well it registers. The 8 m of the loop-closure criterion
# (model/evaluation/closures.py CLOSURE_RADIUS_M): on the validation worlds every false closure above 0.35
# verified overlap was a correct registration (pose error 0.01-0.02 m) of a frame 9.8-21 m away.
ACCEPT_MAX_OFFSET_M: float = 8.0
# The verified overlap at and above which a hit is accepted as a loop closure, chosen for precision 1.0 on
# a validation world (python -m bench.calibrate_accept --split VAL --query-step 3: a world along KITTI 05's
# trajectory, every 6th pose, preset val, seed 0; 152 queries, 27 with a revisit within 8 m): the highest
# false closure scored 0.678, 0.700 is the lowest grid value without one, plus the 0.05 margin. With the
# offset limit the validation worlds of scripts/make_training_data.sh would allow 0.40 (highest false 0.328;
# the real kitti_raw_0005 street's 0.176); it is not lowered: at 0.40 the real os0_loop test recording
# accepted 20 false closures of 47, so these validation data do not bound other places' false scores.
# docs/evaluation.md, "Loop closures".
ACCEPT_MIN_OVERLAP: float = 0.75

# BEV registration is half of a default query's time (docs/benchmarks.md, section 7): 72 yaws x every
# candidate. Registering only the best candidates by the score before BEV (alignment, ring key, descriptor)
# spends it where the order is decided. 25 was chosen on val_city seed 0 (Recall@1 0.931 either way) but
# costs Recall@1 elsewhere: the test split 0.919 -> 0.913, os0_loop's genuine revisits 21 -> 20 of 39
# (docs/evaluation.md, "Fewer BEV registrations"), so the default registers every candidate (0) and 25 is
# an operator's trade of quality for latency.
BEV_CANDIDATES: int = 0

# Chosen from 0 / 10 / 25 on val_city seed 0; on the two deciding val_city towns Recall@1 0.809 -> 0.828 and
# 0.856 -> 0.917 (measured against 100 descriptor candidates).
RING_KEY_CANDIDATES: int = 25


class RecognizerConfig(BaseModel):
    """What the recogniser does, stage by stage. Frozen: a profile is a value."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # candidate generation
    rerank: bool = Field(True, description="re-score the candidates (false: the descriptor's order)")
    candidates: int = Field(RERANK_CANDIDATES, ge=0, description="descriptor candidates re-scored (also "
                            "the pool of the distinct places in the descriptor's order); 0 = no re-scoring")
    candidate_separation_m: float = Field(CANDIDATE_SEPARATION_M, ge=0.0, allow_inf_nan=False,
                                          description="the descriptor's candidates as distinct places of "
                                          "this radius over its best 4 x candidates; 0 = its best")
    ring_key_candidates: int = Field(RING_KEY_CANDIDATES, ge=0, description="also re-score this many "
                                     "keyframes nearest by Scan Context ring key")
    ring_key_separation_m: float = Field(RING_KEY_SEPARATION_M, ge=0.0, allow_inf_nan=False,
                                         description="the ring-key candidates as distinct places")
    # re-scoring
    lateral_offsets_m: tuple[float, ...] = Field(LATERAL_OFFSETS_M, description="sideways views of the "
                                                 "query aligned with each candidate (must include 0)")
    lateral_penalty_per_m: float = Field(LATERAL_PENALTY_PER_M, ge=0.0)
    ring_key_weight: float = Field(RING_KEY_WEIGHT, ge=0.0, description="weight of the ring-key distance")
    descriptor_weight: float = Field(DESCRIPTOR_WEIGHT, ge=0.0, description="weight of the similarity")
    bev_weight: float = Field(BEV_WEIGHT, ge=0.0, description="weight of the BEV registration; 0 = off")
    bev_candidates: int = Field(BEV_CANDIDATES, ge=0, description="register only the best this many "
                                "candidates by the score before BEV (the others get BEV score 0); 0 = all")
    bev_radius_m: float = Field(RADIUS_M, gt=0.0, allow_inf_nan=False)
    bev_max_shift_m: float = Field(MAX_SHIFT_M, ge=0.0, allow_inf_nan=False)
    bev_yaw_steps: int = Field(YAW_STEPS, ge=1, le=360)
    bev_yaw_switch_deg: float = Field(YAW_SWITCH_DEG, ge=0.0, le=180.0)
    # geometric verification: + weight x Over() of the raised pixels under the BEV pose (model/verify.py);
    # off in every profile (as a fused term it raised Recall@1% on some validation towns and lowered Recall@1
    # on others), here for studies (--set)
    verify_weight: float = Field(0.0, ge=0.0, description="weight of the verified overlap; needs BEV")
    # placement and distinct places
    nearest_tolerance_m: float = Field(NEAREST_TOLERANCE_M, ge=0.0, allow_inf_nan=False)
    nearest_heading_tolerance_deg: float = Field(NEAREST_HEADING_TOLERANCE_DEG, ge=0.0, le=180.0)
    min_separation_m: float = Field(MIN_SEPARATION_M, ge=0.0, allow_inf_nan=False,
                                    description="hits within this many metres of a better hit come after "
                                    "every hit that is not; a query may set its own")

    # geometric verification of the best hits and the loop-closure decision (model/recognition/verification.py
    # says why each default)
    verify_top: int = Field(VERIFY_TOP, ge=0, description="register the query to the first this many hits' "
                            "keyframes; 0 = off")
    verify_voxel_m: float = Field(VOXEL_M, gt=0.0, allow_inf_nan=False)
    verify_coarse_voxel_m: float = Field(COARSE_VOXEL_M, gt=0.0, allow_inf_nan=False)
    verify_coarse_correspondence_m: float = Field(COARSE_CORRESPONDENCE_M, gt=0.0, allow_inf_nan=False)
    verify_correspondence_m: float = Field(CORRESPONDENCE_M, gt=0.0, allow_inf_nan=False)
    verify_max_iterations: int = Field(MAX_ITERATIONS, ge=1)
    verify_inlier_m: float = Field(INLIER_M, gt=0.0, allow_inf_nan=False)
    verify_min_points: int = Field(MIN_POINTS, ge=1)
    accept_min_overlap: float = Field(ACCEPT_MIN_OVERLAP, ge=0.0, le=1.0, description="a verified hit is "
                                      "accepted as a loop closure at this verified overlap and above")
    accept_max_offset_m: float = Field(ACCEPT_MAX_OFFSET_M, gt=0.0, allow_inf_nan=False, description="and "
                                       "only when its registered planar offset is at most this (m)")

    @field_validator("lateral_offsets_m")
    @classmethod
    def _offsets_include_zero(cls, offsets: tuple[float, ...]) -> tuple[float, ...]:
        return check_lateral_offsets(offsets)

    @model_validator(mode="after")
    def _verify_needs_bev(self) -> RecognizerConfig:
        if self.verify_weight > 0 and self.bev_weight <= 0:
            raise ValueError("verify_weight needs the BEV term (its pose): set bev_weight > 0")
        if self.verify_weight > 0 and self.bev_candidates:
            raise ValueError("verify_weight needs every candidate's BEV pose: set bev_candidates = 0")
        return self

    def bev_config(self) -> BevConfig:
        """The BEV registration's geometry (model/bev.py); ValueError on a grid no larger than a cell."""
        return BevConfig(radius_m=self.bev_radius_m, max_shift_m=self.bev_max_shift_m,
                         yaw_steps=self.bev_yaw_steps)

    @property
    def reranks(self) -> bool:
        return self.rerank and self.candidates > 0


PROFILES: dict[str, RecognizerConfig] = {
    "default": RecognizerConfig(),
    "fast": RecognizerConfig(rerank=False, verify_top=0),
    "thorough": RecognizerConfig(candidates=2 * RERANK_CANDIDATES,
                                 ring_key_candidates=2 * RING_KEY_CANDIDATES),
}
DEFAULT_PROFILE = "default"


def profile_config(name: str = DEFAULT_PROFILE, overrides: dict[str, Any] | None = None) -> RecognizerConfig:
    """Profile ``name`` with ``overrides`` (field -> value, validated); ValueError naming the known ones."""
    if name not in PROFILES:
        raise ValueError(f"unknown recogniser profile {name!r}; known: {', '.join(PROFILES)}")
    base = PROFILES[name]
    if not overrides:
        return base
    unknown = sorted(set(overrides) - set(RecognizerConfig.model_fields))
    if unknown:
        raise ValueError(f"unknown recogniser field(s) {', '.join(unknown)}; known: "
                         f"{', '.join(RecognizerConfig.model_fields)}")
    config = RecognizerConfig.model_validate({**base.model_dump(), **overrides})
    config.bev_config()
    return config


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["candidates=50", "lateral_offsets_m=[0]"]`` -> {field: value}; values are JSON where they parse
    as JSON, else strings (pydantic validates them against the field's type)."""
    import json

    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"expected key=value, got {item!r}")
        try:
            out[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            out[key.strip()] = text
    return out
