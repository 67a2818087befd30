"""Service settings: one pydantic-settings tree, read from ``CCTNET_*`` environment variables."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from model import PACKAGED_CHECKPOINT
from model.bev import MAX_SHIFT_M, RADIUS_M, YAW_STEPS, BevConfig
from model.recognition.config import (
    ACCEPT_MAX_OFFSET_M,
    ACCEPT_MIN_OVERLAP,
    BEV_CANDIDATES,
    RING_KEY_CANDIDATES,
    VERIFY_TOP,
    RecognizerConfig,
)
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
from service.validation import RowLimits

# Settings field -> the recogniser's config field it overrides (model/recognition/config.py).
RECOGNIZER_FIELDS: dict[str, str] = {
    "rerank_candidates": "candidates",
    "rerank_candidate_separation_m": "candidate_separation_m",
    "rerank_ring_key_candidates": "ring_key_candidates",
    "rerank_ring_key_separation_m": "ring_key_separation_m",
    "rerank_lateral_offsets_m": "lateral_offsets_m",
    "rerank_lateral_penalty_per_m": "lateral_penalty_per_m",
    "rerank_ring_key_weight": "ring_key_weight",
    "rerank_descriptor_weight": "descriptor_weight",
    "rerank_bev_weight": "bev_weight",
    "rerank_bev_candidates": "bev_candidates",
    "rerank_bev_radius_m": "bev_radius_m",
    "rerank_bev_max_shift_m": "bev_max_shift_m",
    "rerank_bev_yaw_steps": "bev_yaw_steps",
    "rerank_bev_yaw_switch_deg": "bev_yaw_switch_deg",
    "rerank_nearest_tolerance_m": "nearest_tolerance_m",
    "rerank_nearest_heading_tolerance_deg": "nearest_heading_tolerance_deg",
    "min_separation_m": "min_separation_m",
    "verify_top": "verify_top",
    "accept_min_overlap": "accept_min_overlap",
    "accept_max_offset_m": "accept_max_offset_m",
}
DEFAULT_MODEL_PATH = PACKAGED_CHECKPOINT
LOOPBACK_NAMES = ("localhost",)
POSTGRES_SCHEMES = ("postgresql://", "postgres://")


class Settings(BaseSettings):
    """Everything the service reads at start-up. ``CCTNET_PORT=9000`` sets ``port``, and so on."""

    model_config = SettingsConfigDict(env_prefix="CCTNET_", extra="ignore")

    host: str = Field("127.0.0.1", description="interface uvicorn binds to")
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Field(Path("data"), description="directory of the embedded SQLite store")
    model_path: Path = Field(DEFAULT_MODEL_PATH, description="CCTNet checkpoint (model.checkpoint format)")
    # The store of record (service/store/open.py): unset = the embedded SQLite file in data_dir (one process);
    # a postgresql:// URL = PostgreSQL, which several replicas share, each following its change feed
    # (service/feed.py). Install the `postgres` extra for it.
    database_url: str | None = Field(None, description="postgresql://user@host:port/db to share the store "
                                     "between replicas; unset = SQLite in data_dir")
    database_pool_min: int = Field(1, ge=1, description="PostgreSQL: connections the pool keeps open")
    database_pool_max: int = Field(8, ge=1, description="PostgreSQL: most connections of the pool; each "
                                   "running store call holds one")
    database_connect_timeout_s: float = Field(30.0, gt=0, allow_inf_nan=False,
                                              description="PostgreSQL: wait this long for a connection")
    # The change feed (service/feed.py). A follower wakes on NOTIFY, and reads the log at least every
    # feed_poll_s without one, which bounds how late a missed notification leaves it. It counts as caught up
    # (GET /readyz) while its last complete read of the log is at most feed_stale_s old.
    feed_poll_s: float = Field(1.0, gt=0, allow_inf_nan=False,
                               description="PostgreSQL: longest wait for a change notification")
    feed_batch: int = Field(500, gt=0, description="PostgreSQL: change-log rows read at a time")
    feed_stale_s: float = Field(5.0, gt=0, allow_inf_nan=False,
                                description="PostgreSQL: a replica whose last complete read of the change "
                                "log is older than this is not ready (GET /readyz)")
    # The log only has to reach back as far as the most lagging replica: one that is further behind (down
    # longer than this) rebuilds its indexes from the store instead, as at start-up. At 100 keyframes/s a
    # day of log is 8.6M rows (docs/scaling.md).
    feed_retention_s: float = Field(86_400.0, ge=0, allow_inf_nan=False,
                                    description="PostgreSQL: change-log rows older than this are removed; "
                                    "0 = keep them all")
    feed_prune_interval_s: float = Field(600.0, gt=0, allow_inf_nan=False,
                                         description="PostgreSQL: how often each replica removes them")

    auth_enabled: bool = Field(True, description="require API keys; may be false only on a loopback host")
    api_key_header: str = "X-API-Key"

    # A request's line and headers: h11 refuses a request whose headers are still incomplete past this
    # many bytes (400), and the request guard refuses complete ones past it (431), so the answer does not
    # depend on how TCP cut the request into segments. 16 KiB is h11's own default.
    max_header_bytes: int = Field(16 * 1024, ge=1024,
                                  description="most bytes of a request's line and headers")
    max_body_bytes: int = Field(32 * 1024 * 1024, gt=0, description="largest accepted request body")
    max_points: int = Field(500_000, gt=0, description="most points in one scan")
    max_json_points: int = Field(10_000, gt=0, description="most points sent as a JSON list")
    max_batch_scans: int = Field(64, gt=0, description="most scans in one batch insert")
    max_k: int = Field(100, gt=0, description="largest k of a query")
    max_page: int = Field(500, gt=0, description="largest page of a list")
    # GET /v1/maps/{map}/closures?format=g2o|csv answers every closure of the map in one body, built in
    # memory: at 20,000 closures a 1.7 MiB g2o body, 116 MiB heap peak and 2.5 s, 1.6x the JSON pages of the
    # same closures (python -m bench.pose_graph_export, 2 shared cores at load 6). Past the cap the JSON list
    # pages through them.
    max_pose_graph_closures: int = Field(
        20_000, gt=0, description="most closures in one pose-graph answer (format=g2o or csv)")
    max_import_bytes: int = Field(
        1024**3, gt=0, description="largest snapshot archive accepted by import (admin only)"
    )
    max_snapshot_bytes: int = Field(2 * 1024**3, gt=0, description="most uncompressed bytes in an import")
    max_snapshot_ratio: float = Field(200.0, gt=1, description="largest compression ratio of an import")
    # Keyframe rows (service/validation.py; the API and snapshot import alike). A row's metadata comes back
    # in every list and query answer that holds it, so its size bounds those answers: 100 hits of 16 KiB.
    max_tags: int = Field(RowLimits.max_tags, ge=0, description="most tags on one keyframe")
    max_id_length: int = Field(RowLimits.max_id_length, gt=0,
                               description="longest robot_id, session_id or tag, in characters")
    max_metadata_bytes: int = Field(RowLimits.max_metadata_bytes, gt=0,
                                    description="largest keyframe metadata, as compact UTF-8 JSON")

    # Slow and stalled clients (service/middleware.py, service/server.py). A client must finish sending
    # its request line and headers within header_timeout_s of connecting (or of its previous answer), and
    # its body within body_timeout_s of the headers; otherwise 408 and the connection is closed. The
    # default body deadline carries a max_import_bytes (1 GiB) archive at about 2 MB/s.
    header_timeout_s: float = Field(10.0, gt=0, allow_inf_nan=False,
                                    description="longest time to receive a request's headers")
    body_timeout_s: float = Field(600.0, gt=0, allow_inf_nan=False,
                                  description="longest time to receive a request's body")

    # Per-key request quotas (service/quotas.py): a token bucket per API key, quota_burst deep, refilled
    # at quota_per_s; past it 429 with Retry-After. The default lets a 10 Hz robot query and add every
    # scan (20 requests/s) without ever waiting, and holds a client stuck in a retry loop to that rate, so
    # one key cannot take the service from the rest of a fleet. Quotas apply to keys: with auth off
    # (loopback only) there are none.
    quota_per_s: float = Field(20.0, ge=0, allow_inf_nan=False,
                               description="requests per second per API key; 0 = no quota")
    quota_burst: int = Field(100, gt=0, description="requests a key may send at once before the rate "
                                                    "applies")

    batch_max_size: int = Field(16, gt=0, description="micro-batching: most scans in one forward pass")
    batch_max_wait_ms: float = Field(5.0, ge=0, description="micro-batching: wait for more scans this long")
    # One intra-op thread by default: on a shared or busy host torch's OpenMP pool spins against other
    # processes (measured: a 16x64 forward pass went from 20 ms to 1 s with 2 threads at load 9 on 2 cores).
    # Micro-batching, not intra-op threads, gives the throughput; raise this on a dedicated many-core box.
    torch_threads: int = Field(
        1, ge=0, description="torch intra-op threads of the encoder; 0 = torch default"
    )
    # bench/inference.py and bench/service_load.py (docs/benchmarks.md): ONNX Runtime is 1.7-2.2x faster per
    # scan on one thread with the shipped model and 1.4-1.7x the request rate at 16 robots, with descriptors
    # equal to PyTorch's (cosine 1 - 1e-7) and the identical test-split table. The cost: a one-off export at
    # start-up (1.4 s for the shipped model).
    encoder_backend: Literal["torch", "onnx"] = Field(
        "onnx", description="'onnx' exports the model once at start-up and runs it with ONNX Runtime; "
        "'torch' runs it with PyTorch eagerly")
    # bench/load.py, 10 minutes at 16 clients (docs/reliability.md): with the arena the server's RSS rose
    # 1372 -> 1482 MiB (lower envelope) and was still rising; without it it stayed at 576-610 MiB. The cost:
    # 23.5 -> 16.3 req/s in the same pair of (contended) runs.
    onnx_memory_pattern: bool = Field(
        True, description="onnx backend: ONNX Runtime's memory patterns (enable_mem_pattern), one planned "
        "allocation pattern kept per input shape (every micro-batch size is a new shape); same outputs")
    onnx_memory_arena: bool = Field(
        False, description="onnx backend: ONNX Runtime's CPU memory arena (enable_cpu_mem_arena), which "
        "keeps the buffers of earlier forward passes for reuse and grows when a batch does not fit what it "
        "holds (faster; the resident memory rose throughout 10 minutes of load); false returns every buffer "
        "to the process allocator after each pass (same outputs)")
    # The query pipeline (model/recognition): a named profile, and the rerank_* / min_separation_m fields
    # below as overrides. Those fields show the default profile's values; only the ones set (environment
    # or keyword) override the chosen profile (RECOGNIZER_FIELDS, ``recognizer_config``).
    recognizer_profile: str = Field(
        "default", description="the recogniser's profile (model.recognition.PROFILES): default (the "
        "re-ranked order), fast (the descriptor's order) or thorough (twice the candidates)")
    # Each default below is the recogniser's default profile; why each value was chosen, with the
    # validation figure that chose it, is written beside its constant in model/rerank.py and model/bev.py.
    rerank_candidates: int = Field(
        RERANK_CANDIDATES, ge=0, description="0 = off; how many descriptor candidates are re-ranked by "
        "range-image alignment (model/rerank.py) before the k best are returned; needs maps that keep their "
        "range images")
    rerank_ring_key_weight: float = Field(
        RING_KEY_WEIGHT, ge=0.0, description="weight of the ring-key term in the re-ranking score (alignment "
        "peak - weight * ring-key distance / RING_KEY_SCALE; model/rerank.py); 0 = order by the alignment "
        "alone")
    rerank_descriptor_weight: float = Field(
        DESCRIPTOR_WEIGHT, ge=0.0, description="weight of the descriptor similarity (Eq. 11) added to the "
        "re-ranking score (model.rerank.with_descriptor); 0 = the descriptor only chooses the candidates")
    min_separation_m: float = Field(
        MIN_SEPARATION_M, ge=0.0, allow_inf_nan=False, description="default of a query's min_separation_m: "
        "hits within this many metres (keyframe poses) of a better hit come after every hit that is not; "
        "0 = off")
    # Geometric verification (model/recognition/verification.py) and its loop-closure threshold, calibrated
    # for precision 1.0 on validation worlds (model/evaluation/calibration.py, docs/api.md "Verified hits").
    verify_top: int = Field(VERIFY_TOP, ge=0, description="register the query's scan to the best this many "
                            "hits' keyframe scans (relative pose, verified overlap, accepted); 0 = off")
    accept_min_overlap: float = Field(ACCEPT_MIN_OVERLAP, ge=0.0, le=1.0, description="a verified hit is "
                                      "accepted as a loop closure at this verified overlap and above")
    accept_max_offset_m: float = Field(
        ACCEPT_MAX_OFFSET_M, gt=0.0, allow_inf_nan=False, description="and only when its registered planar "
        "offset is at most this (m): a loop closure is a revisit")
    bev_grid_cache_per_map: int = Field(
        20_000, ge=0, description="BEV grids of recently re-ranked keyframes held per map between queries "
        "(service/bev_cache.py; 450 bytes each); 0 = build every candidate's grid on every query")
    alignment_cache_per_map: int = Field(
        2_000, ge=0, description="pooled range images of recently re-ranked keyframes held per map between "
        "queries (service/alignment_cache.py; 28.8 KB each at 64 x 900); 0 = read and pool every candidate's "
        "range image on every query")
    verification_cache_per_map: int = Field(
        32, ge=0, description="prepared registration clouds of recently verified keyframes held per map "
        "between queries (service/verification_cache.py; over 1 MiB each at 64 x 900); 0 = prepare "
        "every verified keyframe's clouds on every query")
    rerank_candidate_separation_m: float = Field(
        CANDIDATE_SEPARATION_M, ge=0.0, allow_inf_nan=False, description="the descriptor's re-ranked "
        "candidates as distinct places: the first rerank_candidates of model.rerank.distinct_places with "
        "this radius over its best CANDIDATE_POOL_FACTOR (4) x as many; 0 = its best rerank_candidates")
    rerank_bev_weight: float = Field(
        BEV_WEIGHT, ge=0.0, description="weight of the bird's-eye-view registration score (model/bev.py, in "
        "[0, 1]) added to the re-ranking score (model.rerank.with_bev); 0 = off")
    rerank_bev_candidates: int = Field(
        BEV_CANDIDATES, ge=0, description="BEV-register only the best this many candidates by the score "
        "before BEV (the others get BEV score 0; model.recognition.config.BEV_CANDIDATES); 0 = all")
    rerank_bev_radius_m: float = Field(
        RADIUS_M, gt=0.0, allow_inf_nan=False, description="the BEV grids cover +-this many metres around "
        "the sensor (model.bev.RADIUS_M; 2 m cells); more also costs more, the FFT side growing with it")
    rerank_bev_max_shift_m: float = Field(
        MAX_SHIFT_M, ge=0.0, allow_inf_nan=False, description="shifts up to this many metres are searched "
        "by the BEV registration (model.bev.MAX_SHIFT_M)")
    rerank_bev_yaw_steps: int = Field(
        YAW_STEPS, ge=1, le=360, description="yaw angles tried by the BEV registration, evenly over the turn "
        "(model.bev.YAW_STEPS); each costs one FFT per query, so fewer are cheaper and coarser")
    rerank_bev_yaw_switch_deg: float = Field(
        YAW_SWITCH_DEG, ge=0.0, le=180.0, description="with the BEV term on, a hit's yaw is BEV's instead of "
        "the range-image alignment's where the two differ by more than this many degrees "
        "(model.rerank.combined_yaw); 180 = always the alignment's")
    rerank_lateral_offsets_m: tuple[float, ...] = Field(
        LATERAL_OFFSETS_M, description="sideways sensor offsets (metres, +left; must include 0) from which "
        "the query is also aligned with each candidate (model.rerank.align_lateral), as a JSON list, e.g. "
        "CCTNET_RERANK_LATERAL_OFFSETS_M='[0, -3.6, 3.6]'; [0] = the scan as taken only")
    rerank_lateral_penalty_per_m: float = Field(
        LATERAL_PENALTY_PER_M, ge=0.0, description="alignment score taken off per metre of lateral offset "
        "before the candidates are ordered")
    rerank_ring_key_candidates: int = Field(
        RING_KEY_CANDIDATES, ge=0, description="re-rank also this many keyframes nearest to the query by "
        "Scan Context ring key (beside the descriptor's rerank_candidates; the same filters apply); 0 = the "
        "descriptor's only")
    rerank_ring_key_separation_m: float = Field(
        RING_KEY_SEPARATION_M, ge=0.0, allow_inf_nan=False, description="the ring-key candidates as distinct "
        "places: the first rerank_ring_key_candidates of model.rerank.distinct_places with this radius over "
        "the CANDIDATE_POOL_FACTOR (4) x as many nearest by ring key; 0 = the nearest ones")
    rerank_nearest_tolerance_m: float = Field(
        NEAREST_TOLERANCE_M, ge=0.0, allow_inf_nan=False, description="with the BEV term on, the top hit is "
        "handed to the re-ranked candidate that stands nearest where the top hit's BEV registration places "
        "the query, among those whose registrations place it within this many metres of there "
        "(model.rerank.nearest_agreeing; the two swap places in the list); 0 = off")
    rerank_nearest_heading_tolerance_deg: float = Field(
        NEAREST_HEADING_TOLERANCE_DEG, ge=0.0, le=180.0, description="with the nearest step on, a candidate "
        "agrees only if its BEV registration also turns the query to within this many degrees of the "
        "heading the top hit's gives it (model.rerank.nearest_agreeing); 180 = the placement alone")
    hnsw_m: int = Field(32, gt=1, description="HNSW graph degree for maps created with index kind hnsw")
    # bench/search.py (docs/benchmarks.md): efSearch 256 keeps recall@1 >= 0.996 of exact search up to 1M
    # keyframes at p50 0.42 ms (100k) / 0.84 ms (1M); 64 drops to 0.985 / 0.966.
    hnsw_ef_search: int = Field(256, gt=0, description="HNSW search breadth (efSearch)")

    @field_validator("rerank_lateral_offsets_m")
    @classmethod
    def _offsets_include_zero(cls, offsets: tuple[float, ...]) -> tuple[float, ...]:
        return check_lateral_offsets(offsets)

    @model_validator(mode="after")
    def _recognizer_config_is_valid(self) -> Settings:
        self.recognizer_config()  # ValueError on an unknown profile or a BEV grid no larger than a cell
        return self

    def recognizer_config(self) -> RecognizerConfig:
        """The profile ``recognizer_profile`` with the rerank_* / min_separation_m fields that were set."""
        from model.recognition.config import profile_config

        overrides = {RECOGNIZER_FIELDS[name]: getattr(self, name)
                     for name in self.model_fields_set if name in RECOGNIZER_FIELDS}
        return profile_config(self.recognizer_profile, overrides)

    def bev_config(self) -> BevConfig:
        """The BEV registration's geometry (model/bev.py) of the recogniser's config."""
        return self.recognizer_config().bev_config()

    def row_limits(self) -> RowLimits:
        return RowLimits(max_tags=self.max_tags, max_id_length=self.max_id_length,
                         max_metadata_bytes=self.max_metadata_bytes)

    @property
    def db_path(self) -> Path:
        return self.data_dir / "cctnet.sqlite3"

    def host_is_loopback(self) -> bool:
        if self.host in LOOPBACK_NAMES:
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def check(self) -> None:
        """Refuse unsafe combinations (raises ValueError with the reason)."""
        if self.database_url is not None and not self.database_url.startswith(POSTGRES_SCHEMES):
            raise ValueError(f"CCTNET_DATABASE_URL must start with {' or '.join(POSTGRES_SCHEMES)}")
        if self.database_pool_min > self.database_pool_max:
            raise ValueError("CCTNET_DATABASE_POOL_MIN exceeds CCTNET_DATABASE_POOL_MAX")
        if not self.auth_enabled and not self.host_is_loopback():
            raise ValueError(
                f"auth may be disabled only on a loopback host, not on {self.host!r}; "
                "set CCTNET_AUTH_ENABLED=true or bind to 127.0.0.1"
            )


class ReplaySettings(BaseSettings):
    """``cctnet replay`` (service/replay.py): defaults of its options, from ``CCTNET_REPLAY_*``."""

    model_config = SettingsConfigDict(env_prefix="CCTNET_REPLAY_", extra="ignore")

    pose_tolerance_s: float = Field(0.05, gt=0.0, allow_inf_nan=False, description="a scan takes the pose "
                                    "stamped nearest to it when within this many seconds (half a 10 Hz "
                                    "LiDAR period), else it has none and is skipped")
    k: int = Field(5, gt=0, description="hits asked for per scan")
    exclude_recent_s: float = Field(30.0, ge=0.0, allow_inf_nan=False, description="keyframes of the bag's "
                                    "own session closer than this in time are no loop closures (the robot's "
                                    "immediate past)")
    information_scale: float = Field(1.0, gt=0.0, allow_inf_nan=False, description="multiplies the loop "
                                     "closures' planar information in the g2o file (service/pose_graph.py)")
    odometry_information_xy: float = Field(100.0, gt=0.0, allow_inf_nan=False, description="information "
                                           "(1/m^2) of x and y of the odometry edges between consecutive "
                                           "scans in the g2o file")
    odometry_information_theta: float = Field(1000.0, gt=0.0, allow_inf_nan=False, description="information "
                                              "(1/rad^2) of the heading of the odometry edges")
    timeout_s: float = Field(60.0, gt=0.0, description="HTTP timeout of one localize call")
