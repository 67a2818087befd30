"""Request (``*Create`` / ``*In``) and response (``*Public`` / ``*Out``) shapes of the v1 API.

Scans never travel inside these models except as a tiny ``points`` list; binary scans come as a multipart
``scan`` file (metadata in a ``meta`` part holding this JSON) or as a raw body (metadata in the ``meta``
query parameter). See docs/api.md.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from service.codec import MAX_RANGE_M
from service.validation import (
    ROTATION_TOLERANCE,
    check_id,
    check_pose,
    check_row,
    limits_from_context,
    storable_text_problem,
)

MAP_NAME_PATTERN = r"^[a-z0-9][a-z0-9_.-]{0,62}$"
MAX_ID_LEN = 128  # API key names; keyframe ids and tags are bounded by the settings (service/validation.py)
MAX_DESCRIPTION_LEN = 1000

Role = Literal["read", "write", "admin"]
IndexKind = Literal["flat", "hnsw"]

_POSE_EXAMPLE = {"position": [12.5, -3.0, 0.0], "quaternion": [0.0, 0.0, 0.3826834, 0.9238795]}


class RequestModel(BaseModel):
    """Base of every request model: an unknown field is a 422 naming it, never silently ignored (a
    misspelt filter would otherwise be no filter)."""

    model_config = ConfigDict(extra="forbid")


class ErrorOut(BaseModel):
    code: str = Field(description="stable machine-readable name of the error", examples=["map_not_found"])
    detail: str = Field(description="human-readable explanation", examples=["no map named 'town'"])


# ------------------------------------------------------------------------------------------------- sensors
class LidarGeometry(RequestModel):
    """Explicit range-image geometry (model.range_image.LidarSpec)."""

    name: str = Field("custom", max_length=64)
    beams: int = Field(gt=0, le=1024, description="image height (laser rings)")
    width: int = Field(gt=0, le=8192, description="image width (columns per revolution)")
    fov_up_deg: float = Field(ge=-90, le=90)
    fov_down_deg: float = Field(ge=-90, le=90, description="magnitude of the lowest elevation")
    max_range: float = Field(gt=0, le=MAX_RANGE_M, allow_inf_nan=False,
                             description="metres; at most the store's range encoding (1 cm steps in uint16)")
    min_range: float = Field(0.5, ge=0, allow_inf_nan=False)

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"name": "HDL-64E", "beams": 64, "width": 900, "fov_up_deg": 3.0, "fov_down_deg": 25.0,
         "max_range": 80.0, "min_range": 0.5}]})


# ------------------------------------------------------------------------------------------------- poses
class PoseIn(RequestModel):
    """A LiDAR-to-world pose: either a 4x4 ``matrix`` or ``position`` + ``quaternion`` (qx, qy, qz, qw)."""

    matrix: list[list[float]] | None = Field(None, description="4x4 row-major homogeneous transform")
    position: list[float] | None = Field(None, min_length=3, max_length=3, description="x, y, z metres")
    quaternion: list[float] | None = Field(None, min_length=4, max_length=4, description="qx, qy, qz, qw")

    model_config = ConfigDict(json_schema_extra={"examples": [_POSE_EXAMPLE]})

    @model_validator(mode="after")
    def _one_form(self) -> PoseIn:
        if self.matrix is not None:
            if self.position is not None or self.quaternion is not None:
                raise ValueError("give either matrix or position+quaternion, not both")
            if len(self.matrix) != 4 or any(len(row) != 4 for row in self.matrix):
                raise ValueError("matrix must be 4x4 finite numbers")
            check_pose(self.matrix, "matrix")
        else:
            if self.position is None:
                raise ValueError("give a matrix, or position (and optionally quaternion)")
            vals = list(self.position) + list(self.quaternion or [])
            if not all(math.isfinite(v) for v in vals):
                raise ValueError("position and quaternion must be finite")
            if self.quaternion is not None and np.linalg.norm(self.quaternion) < ROTATION_TOLERANCE:
                raise ValueError("the quaternion must be non-zero")
        return self

    def to_matrix(self) -> np.ndarray:
        if self.matrix is not None:
            return np.asarray(self.matrix, dtype=np.float64)
        m = np.eye(4)
        m[:3, 3] = self.position
        if self.quaternion is not None:
            x, y, z, w = np.asarray(self.quaternion, dtype=np.float64) / np.linalg.norm(self.quaternion)
            m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
        return m


class PoseOut(BaseModel):
    matrix: list[list[float]] = Field(description="4x4 row-major LiDAR-to-world transform")
    position: list[float] = Field(description="x, y, z metres")
    yaw_deg: float = Field(description="heading about z, degrees in (-180, 180]")

    @classmethod
    def from_matrix(cls, m: np.ndarray) -> PoseOut:
        m = np.asarray(m, dtype=np.float64).reshape(4, 4)
        return cls(matrix=m.tolist(), position=m[:3, 3].tolist(),
                   yaw_deg=math.degrees(math.atan2(m[1, 0], m[0, 0])))


# ------------------------------------------------------------------------------------------------- maps
class MapCreate(RequestModel):
    name: str = Field(pattern=MAP_NAME_PATTERN, description="lower-case letters, digits, '_', '.', '-'")
    sensor: str | None = Field(None, description="a LiDAR preset name (GET /v1/model lists the model's own)")
    geometry: LidarGeometry | None = Field(None, description="explicit geometry instead of a preset")
    index_kind: IndexKind = "flat"
    description: str = Field("", max_length=MAX_DESCRIPTION_LEN)
    keep_range_images: bool = Field(True, description="store each scan's compressed range image so the map "
                                                      "can be re-embedded when the model changes")
    store_column_features: bool = Field(
        True, description="store each keyframe's column features (float16, about 0.4 MB for the full "
                          "256x900 CCTNet) so the yaw of a hit costs no forward pass; false recomputes them "
                          "for the k hits of each query from the stored range images (one extra batched "
                          "forward pass per query, about 8x less storage); needs keep_range_images")

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"name": "town", "sensor": "HDL-64E", "index_kind": "flat", "description": "depot loop"}]})

    @model_validator(mode="after")
    def _sensor_or_geometry(self) -> MapCreate:
        if self.sensor is not None and self.geometry is not None:
            raise ValueError("give either sensor (a preset) or geometry, not both")
        if not self.store_column_features and not self.keep_range_images:
            raise ValueError("store_column_features=false needs keep_range_images=true (yaw is recomputed "
                             "from the stored range images)")
        return self

    @field_validator("description")
    @classmethod
    def _storable_description(cls, v: str) -> str:
        if (problem := storable_text_problem(v)) is not None:
            raise ValueError(problem)
        return v


class MapStats(BaseModel):
    keyframes: int
    bytes: int = Field(description="stored bytes of the map's keyframes (descriptors, features, images)")


class MapPublic(BaseModel):
    name: str
    geometry: LidarGeometry
    index_kind: IndexKind
    description: str
    keep_range_images: bool
    store_column_features: bool
    created_at: float = Field(description="Unix time, seconds")
    model_checksum: str = Field(description="sha256 of the checkpoint that made the map's descriptors")
    needs_reembed: bool = Field(description="true when the loaded model differs from model_checksum")
    stats: MapStats


class MapList(BaseModel):
    items: list[MapPublic]
    next_cursor: str | None = Field(None, description="pass as ?cursor= for the next page; null at the end")


# ------------------------------------------------------------------------------------------------- keyframes
class ScanFields(RequestModel):
    """How the scan travels when it is not a multipart file or a raw body."""

    points: list[list[float]] | None = Field(
        None, description="tiny scans only: [[x, y, z], ...] or [[x, y, z, intensity], ...]")
    format: str | None = Field(None, description="kitti_bin, npy, pcd, ply or ros2_pointcloud2 (a ROS 2 "
                                "PointCloud2 in CDR bytes); detected when omitted, except ros2_pointcloud2")


class KeyframeCreate(ScanFields):
    pose: PoseIn
    timestamp: float = Field(0.0, allow_inf_nan=False, description="sensor time, seconds")
    robot_id: str = Field("", description="at most CCTNET_MAX_ID_LENGTH characters")
    session_id: str = Field("", description="at most CCTNET_MAX_ID_LENGTH characters")
    tags: list[str] = Field(default_factory=list, description="at most CCTNET_MAX_TAGS tags of at most "
                                                              "CCTNET_MAX_ID_LENGTH characters each")
    metadata: dict[str, Any] = Field(default_factory=dict, description="finite JSON, at most "
                                                                       "CCTNET_MAX_METADATA_BYTES as JSON")

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"pose": _POSE_EXAMPLE, "timestamp": 12.3, "robot_id": "r1", "session_id": "2026-12-12a",
         "tags": ["depot"], "metadata": {"frame": 120}}]})

    @model_validator(mode="after")
    def _row_rules(self, info: ValidationInfo) -> KeyframeCreate:
        # The same rules as snapshot import (service/validation.py), with the server's limits as context.
        check_row(self.pose.to_matrix(), self.timestamp, self.robot_id, self.session_id, self.tags,
                  self.metadata, limits_from_context(info.context))
        return self


class KeyframeBatchCreate(RequestModel):
    keyframes: list[KeyframeCreate] = Field(min_length=1, description="one entry per scan, in part order")


class KeyframePublic(BaseModel):
    id: int
    map: str
    pose: PoseOut
    timestamp: float
    robot_id: str
    session_id: str
    tags: list[str]
    metadata: dict[str, Any]
    created_at: float
    has_range_image: bool
    model_checksum: str


class KeyframeList(BaseModel):
    items: list[KeyframePublic]
    next_cursor: str | None = None


class KeyframeBatchOut(BaseModel):
    items: list[KeyframePublic]


# ------------------------------------------------------------------------------------------------- queries
class QueryFilters(RequestModel):
    exclude_session_within_s: float | None = Field(
        None, ge=0, description="skip keyframes of the query's session_id closer than this in time")
    exclude_session_last_n: int | None = Field(
        None, ge=0, description="skip the last N keyframes added by the query's session_id")
    exclude_ids: list[int] = Field(default_factory=list, max_length=10_000)
    pose_prior: PoseIn | None = Field(None, description="keep only keyframes within radius_m of this pose")
    radius_m: float | None = Field(None, gt=0)
    min_similarity: float = Field(0.0, ge=0, le=1)
    accepted_only: bool = Field(
        False, description="return only the hits whose geometric verification accepted them as a loop "
        "closure (Hit.accepted); the others are dropped, so fewer than k (or no) hits can come back")

    @model_validator(mode="after")
    def _prior_needs_radius(self) -> QueryFilters:
        if (self.pose_prior is None) != (self.radius_m is None):
            raise ValueError("pose_prior and radius_m go together")
        return self


RERANK_DESCRIPTION = (
    "re-rank the descriptor's best CCTNET_RERANK_CANDIDATES (default 75) candidates by range-image "
    "alignment before the k best are returned (see QueryOut.ranking); false keeps the descriptor's order")
Ranking = Literal["descriptor", "range_alignment"]
SEPARATION_DESCRIPTION = (
    "distinct places first: walking down the ranked candidates, one within this many metres (keyframe poses) "
    "of a better hit already kept moves behind every kept one, so the k hits show k places where the "
    "candidates hold them (model.rerank.distinct_places; nothing is dropped, the best hit stays first, "
    "before the nearest-frame step of QueryOut.ranking). "
    "The candidates are the re-ranked ones, or with the descriptor's order its best "
    "max(k, CCTNET_RERANK_CANDIDATES). 0 = off; null = the server's CCTNET_MIN_SEPARATION_M")


class QueryIn(ScanFields):
    k: int = Field(5, gt=0)
    session_id: str | None = Field(None, description="the querying session (at most "
                                                     "CCTNET_MAX_ID_LENGTH characters)")
    timestamp: float | None = Field(None, allow_inf_nan=False,
                                    description="the query's time (for exclude_session_within_s)")
    filters: QueryFilters = Field(default_factory=QueryFilters)
    rerank: bool = Field(True, description=RERANK_DESCRIPTION)
    min_separation_m: float | None = Field(None, ge=0, allow_inf_nan=False,
                                           description=SEPARATION_DESCRIPTION)

    model_config = ConfigDict(json_schema_extra={"examples": [
        {"k": 5, "session_id": "2026-12-12a", "timestamp": 300.0,
         "filters": {"exclude_session_within_s": 30.0, "min_similarity": 0.5}}]})

    @model_validator(mode="after")
    def _session_filters(self, info: ValidationInfo) -> QueryIn:
        if self.session_id is not None:
            check_id(self.session_id, "session_id", limits_from_context(info.context))
        f = self.filters
        if (f.exclude_session_within_s is not None or f.exclude_session_last_n is not None) \
                and self.session_id is None:
            raise ValueError("session filters need the query's session_id")
        if f.exclude_session_within_s is not None and self.timestamp is None:
            raise ValueError("exclude_session_within_s needs the query's timestamp")
        return self


class LocalizeIn(KeyframeCreate):
    """Loop-closure mode: query with the keyframe's own session and time, then add it (``?add=true``)."""

    k: int = Field(5, gt=0)
    filters: QueryFilters = Field(default_factory=QueryFilters)
    rerank: bool = Field(True, description=RERANK_DESCRIPTION)
    min_separation_m: float | None = Field(None, ge=0, allow_inf_nan=False,
                                           description=SEPARATION_DESCRIPTION)


class RelativePose(BaseModel):
    """Where the query's sensor stands in the keyframe's sensor frame, by registration of the two scans
    (small_gicp GICP from the re-scoring's yaw and BEV offset): a point p of the query's scan lies at
    matrix @ p in the keyframe's frame. This is a pose-graph edge from the keyframe to the query."""

    matrix: list[list[float]] = Field(description="4x4 row-major keyframe_T_query")
    position: list[float] = Field(min_length=3, max_length=3, description="x, y, z metres")
    quaternion: list[float] = Field(min_length=4, max_length=4, description="rotation x, y, z, w")
    yaw_deg: float = Field(description="the rotation about z, degrees: the query's heading in the keyframe's "
                                       "frame (minus the hit's yaw_deg convention)")
    information: list[list[float]] = Field(
        description="6x6 information matrix of the pose, order tx, ty, tz, rx, ry, rz (a right perturbation, "
                    "g2o EDGE_SE3's order): the registration's Gauss-Newton Hessian, symmetric positive "
                    "semi-definite; it treats every correspondence as independent, so scale it down for a "
                    "back-end that needs calibrated uncertainty")
    fitness_rmse_m: float | None = Field(description="RMSE (m) of the correspondences within 0.4 m after "
                                                     "registration; null when there were none")
    verified_overlap: float = Field(ge=0.0, le=1.0, description="as overlap_estimate")
    converged: bool


class Hit(BaseModel):
    keyframe_id: int
    similarity: float = Field(
        description="Eq. 11: (cos(dq, dr) + 1) / 2 of the descriptors, in [0, 1]. Hits are sorted by it only "
                    "when the response's ranking is 'descriptor' and min_separation_m is 0; with "
                    "'range_alignment' they are sorted by the re-ranking score (see QueryOut.ranking: "
                    "the top one may be swapped for a nearer frame), and "
                    "with a separation distinct places come first, so similarities need not decrease down "
                    "the list")
    overlap_estimate: float | None = Field(
        description="for a verified hit (verified: true) its verified overlap in [0, 1]: after registering "
                    "the query's scan to the keyframe's (relative_pose), the share of the query's raised "
                    "points (0.5 m above its ground, in 0.5 m voxels) with a keyframe point within "
                    "0.4 m (docs/api.md, 'Verified hits'); null for a hit that was not verified")
    yaw_deg: float = Field(description="relative yaw of the query against the keyframe, degrees in "
                                       "(-180, 180]: the query is the keyframe rotated by yaw_deg about z. "
                                       "From the range-image alignment when the ranking is "
                                       "'range_alignment' (or from the BEV registration where the two "
                                       "differ by more than CCTNET_RERANK_BEV_YAW_SWITCH_DEG), else from "
                                       "the column features")
    yaw_score: float = Field(
        description="peak of the normalised circular cross-correlation that gave yaw_deg, in [-1, 1]: of the "
                    "two range images when the ranking is 'range_alignment' (the main part of the re-ranking "
                    "score), of the column features when it is 'descriptor' (a confidence of the yaw only)")
    bev_score: float | None = Field(
        None, description="bird's-eye-view registration score of query and keyframe in [0, 1] (model/bev.py: "
                          "the best normalised correlation of their top-down occupancy grids over yaw and "
                          "shift), part of the re-ranking score when CCTNET_RERANK_BEV_WEIGHT > 0; null when "
                          "it was not computed")
    bev_offset_m: list[float] | None = Field(
        None, min_length=2, max_length=2,
        description="where the query's sensor stands in the keyframe's sensor frame, x and y in metres, by "
                    "the BEV registration's shift (model/bev.py: 2 m cells, so good to about a cell; "
                    "model.bev.placed_query_xy carries it onto the map with the keyframe's pose). With "
                    "yaw_deg it is the query's planar pose relative to the keyframe, e.g. a loop-closure "
                    "constraint's first guess. Null when the BEV term is off")
    verified: bool = Field(False, description="the query's scan was registered to this keyframe's scan (the "
                           "best CCTNET_VERIFY_TOP hits, default 5, of a map that keeps range images)")
    accepted: bool = Field(False, description="verified and accepted as a loop closure: the registration "
                           "converged and its verified overlap reached CCTNET_ACCEPT_MIN_OVERLAP (calibrated "
                           "for precision 1.0 on validation worlds); false for unverified hits")
    relative_pose: RelativePose | None = Field(None, description="the registration's result; null when not "
                                               "verified")
    pose: PoseOut
    timestamp: float
    robot_id: str
    session_id: str
    tags: list[str]
    metadata: dict[str, Any]


class Timings(BaseModel):
    decode_ms: float
    encode_ms: float
    search_ms: float
    rerank_ms: float = Field(description="re-ranking: loading the candidates' range images and aligning the "
                                          "query with them; 0 when that stage did not run")
    total_ms: float


class QueryOut(BaseModel):
    map: str
    hits: list[Hit]
    ranking: Ranking = Field(
        description="'range_alignment': the descriptor's best max(k, CCTNET_RERANK_CANDIDATES) candidates "
                    "(after the filters), and the CCTNET_RERANK_RING_KEY_CANDIDATES nearest by ring key "
                    "(one per place, CCTNET_RERANK_RING_KEY_SEPARATION_M), were re-ordered by the re-ranking "
                    "score (how well the query's range image aligns with "
                    "theirs, yaw_score, with the ring-key, descriptor and BEV terms of docs/api.md) and the "
                    "first k kept; 'descriptor': hits in descriptor similarity "
                    "order (re-ranking off by setting or request, the map keeps no range images, or a "
                    "candidate has none). Either order then lists distinct places first when the request's "
                    "min_separation_m (default CCTNET_MIN_SEPARATION_M, 50) is above 0. With "
                    "'range_alignment' and the BEV term on, the top hit last swaps places with the re-ranked "
                    "candidate standing nearest where its BEV registration places the query, among those "
                    "that place it within CCTNET_RERANK_NEAREST_TOLERANCE_M (8) and turn it within "
                    "CCTNET_RERANK_NEAREST_HEADING_TOLERANCE_DEG (20) alike (docs/api.md)")
    timings: Timings


class LocalizeOut(QueryOut):
    keyframe: KeyframePublic | None = Field(None, description="the added keyframe (null with add=false)")
    closures: list[int] = Field(
        default_factory=list, description="ids of the loop closures recorded from this call's accepted hits "
        "(one per accepted hit, with add=true only; GET /v1/maps/{map}/closures lists them)")


class ClosurePublic(BaseModel):
    """A loop closure the service recorded: localize with add=true gave the new keyframe an accepted hit."""

    id: int
    map: str
    keyframe_id: int = Field(description="the new keyframe (the localize call's scan)")
    matched_keyframe_id: int = Field(description="the older keyframe of the accepted hit")
    similarity: float = Field(description="the hit's descriptor similarity (Eq. 11)")
    relative_pose: RelativePose = Field(
        description="the hit's verified registration: matrix is matched_T_new, the new keyframe's sensor "
                    "in the matched keyframe's frame (a pose-graph edge from matched_keyframe_id to "
                    "keyframe_id)")
    created_at: float = Field(description="Unix time, seconds, when it was recorded")


class ClosureList(BaseModel):
    items: list[ClosurePublic]
    next_cursor: str | None = None


class DescriptorIn(ScanFields):
    sensor: str | None = Field(None, description="preset for the projection; the model's own by default")
    geometry: LidarGeometry | None = None


class DescriptorOut(BaseModel):
    descriptor: list[float] = Field(description="L2-normalised global descriptor")
    dim: int
    model_checksum: str
    timings: Timings


class ReembedOut(BaseModel):
    map: str
    reembedded: int
    model_checksum: str


# ------------------------------------------------------------------------------------------------- system
class HealthOut(BaseModel):
    status: Literal["ok"] = "ok"


class ReadyOut(BaseModel):
    ready: bool
    model_loaded: bool
    maps: int
    caught_up: bool = Field(True, description="this replica's indexes hold every write of the shared store "
                            "(PostgreSQL: its change feed was read to the end within CCTNET_FEED_STALE_S); "
                            "always true on the embedded SQLite store")
    feed_sequence: int | None = Field(None, description="the last change-feed entry applied; null without "
                                      "a shared store")


class ModelInfo(BaseModel):
    name: str
    version: str
    checksum: str
    input_height: int
    input_width: int
    descriptor_dim: int
    geometry: LidarGeometry = Field(description="the sensor geometry the model was trained with")


# ------------------------------------------------------------------------------------------------- api keys
class ApiKeyCreate(RequestModel):
    name: str = Field(min_length=1, max_length=MAX_ID_LEN)
    role: Role

    @field_validator("name")
    @classmethod
    def _strip(cls, v: str) -> str:
        if (problem := storable_text_problem(v)) is not None:
            raise ValueError(problem)
        return v.strip()


class ApiKeyPublic(BaseModel):
    id: int
    name: str
    role: Role
    created_at: float


class ApiKeyCreated(ApiKeyPublic):
    key: str = Field(description="the secret, shown once; only its hash is stored")


class ApiKeyList(BaseModel):
    items: list[ApiKeyPublic]
