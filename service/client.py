"""A thin client for the CCTNet service, sync (:class:`Client`) and async (:class:`AsyncClient`).

Imports httpx and numpy only (no torch, no server code), so robots can use it.

Scans go as KITTI float32 ``(N, 4)`` bytes in a multipart body (``points`` arrays), or as raw file bytes
of any supported format (``scan_bytes`` + ``filename``/``fmt``).

Exceptions::

    CCTNetError                 base of everything this module raises
    +-- TransportError          the service could not be reached / timed out (wraps httpx errors)
    +-- ApiError                the service answered an error; .status, .code, .detail
        +-- BadRequest          400, 413, 415, 422: the request was refused, nothing was written
        +-- Unauthorized        401: missing or unknown API key
        +-- Forbidden           403: the key's role is too low
        +-- NotFound            404
        +-- Conflict            409: exists already, or the map needs re-embedding
        +-- ServerError         5xx
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import httpx
import numpy as np

DEFAULT_TIMEOUT_S = 60.0
Ranking = Literal["descriptor", "range_alignment"]
API_KEY_HEADER = "X-API-Key"

__all__ = [
    "ApiError",
    "AsyncClient",
    "BadRequest",
    "CCTNetError",
    "Client",
    "Conflict",
    "Descriptor",
    "Forbidden",
    "Hit",
    "Keyframe",
    "MapInfo",
    "NotFound",
    "QueryResult",
    "ServerError",
    "TransportError",
    "Unauthorized",
]


# ------------------------------------------------------------------------------------------------- errors
class CCTNetError(Exception):
    """Base class of every error this client raises."""


class TransportError(CCTNetError):
    """The request did not get an HTTP answer (connection refused, timeout, ...)."""


class ApiError(CCTNetError):
    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(f"{status} {code}: {detail}")
        self.status = status
        self.code = code
        self.detail = detail


class BadRequest(ApiError):
    pass


class Unauthorized(ApiError):
    pass


class Forbidden(ApiError):
    pass


class NotFound(ApiError):
    pass


class Conflict(ApiError):
    pass


class ServerError(ApiError):
    pass


_BY_STATUS: dict[int, type[ApiError]] = {401: Unauthorized, 403: Forbidden, 404: NotFound, 409: Conflict}


def _raise_for(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    try:
        body = response.json()
        code, detail = str(body["code"]), str(body["detail"])
    except (ValueError, KeyError, TypeError):
        code, detail = "http_error", response.text[:500]
    status = response.status_code
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else BadRequest)
    raise cls(status, code, detail)


# ------------------------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Pose:
    matrix: np.ndarray
    position: tuple[float, float, float]
    yaw_deg: float

    @classmethod
    def parse(cls, d: dict[str, Any]) -> Pose:
        return cls(np.asarray(d["matrix"], dtype=np.float64), tuple(d["position"]), float(d["yaw_deg"]))


@dataclass(frozen=True)
class Keyframe:
    id: int
    map: str
    pose: Pose
    timestamp: float
    robot_id: str
    session_id: str
    tags: list[str]
    metadata: dict[str, Any]
    has_range_image: bool

    @classmethod
    def parse(cls, d: dict[str, Any]) -> Keyframe:
        return cls(
            d["id"],
            d["map"],
            Pose.parse(d["pose"]),
            d["timestamp"],
            d["robot_id"],
            d["session_id"],
            list(d["tags"]),
            dict(d["metadata"]),
            bool(d["has_range_image"]),
        )


@dataclass(frozen=True)
class Hit:
    keyframe_id: int
    similarity: float
    overlap_estimate: float | None
    yaw_deg: float
    yaw_score: float
    pose: Pose
    timestamp: float
    session_id: str
    metadata: dict[str, Any]
    verified: bool = False
    accepted: bool = False
    relative_pose: dict[str, Any] | None = None  # the response's RelativePose (docs/api.md)

    @classmethod
    def parse(cls, d: dict[str, Any]) -> Hit:
        return cls(
            d["keyframe_id"],
            d["similarity"],
            d["overlap_estimate"],
            d["yaw_deg"],
            d["yaw_score"],
            Pose.parse(d["pose"]),
            d["timestamp"],
            d["session_id"],
            dict(d["metadata"]),
            bool(d.get("verified", False)),
            bool(d.get("accepted", False)),
            d.get("relative_pose"),
        )


@dataclass(frozen=True)
class QueryResult:
    """``ranking``: ``"range_alignment"`` when the hits are the descriptor's best candidates re-ordered by
    range-image alignment (``Hit.yaw_score``; similarities need not decrease), ``"descriptor"`` when they
    are in descriptor similarity order."""

    hits: list[Hit]
    timings: dict[str, float]
    keyframe: Keyframe | None = None  # localize with add=True
    ranking: Ranking = "descriptor"
    closures: list[int] = field(default_factory=list)  # localize with add=True: ids of recorded loop closures

    @classmethod
    def parse(cls, d: dict[str, Any]) -> QueryResult:
        kf = d.get("keyframe")
        # a service from before re-ranking sends no ranking: its hits are in descriptor order
        ranking = d.get("ranking", "descriptor")
        if ranking not in get_args(Ranking):
            raise ValueError(f"unknown ranking {ranking!r}")
        return cls([Hit.parse(h) for h in d["hits"]], dict(d["timings"]), Keyframe.parse(kf) if kf else None,
                   ranking, [int(i) for i in d.get("closures", [])])


@dataclass(frozen=True)
class MapInfo:
    name: str
    geometry: dict[str, Any]
    index_kind: str
    keyframes: int
    bytes: int
    model_checksum: str
    needs_reembed: bool
    raw: dict[str, Any] = field(repr=False, default_factory=dict)

    @classmethod
    def parse(cls, d: dict[str, Any]) -> MapInfo:
        return cls(
            d["name"],
            d["geometry"],
            d["index_kind"],
            d["stats"]["keyframes"],
            d["stats"]["bytes"],
            d["model_checksum"],
            d["needs_reembed"],
            d,
        )


@dataclass(frozen=True)
class Descriptor:
    vector: np.ndarray
    model_checksum: str
    timings: dict[str, float]


# ------------------------------------------------------------------------------------------------- requests
def pose_dict(pose: np.ndarray | dict[str, Any]) -> dict[str, Any]:
    """A 4x4 matrix or an already-built pose dict -> the API's pose JSON."""
    if isinstance(pose, dict):
        return pose
    return {"matrix": np.asarray(pose, dtype=np.float64).reshape(4, 4).tolist()}


def _scan_file(
    points: np.ndarray | None, scan_bytes: bytes | None, filename: str | None
) -> tuple[str, bytes]:
    if (points is None) == (scan_bytes is None):
        raise ValueError("pass exactly one of points or scan_bytes")
    if points is not None:
        arr = np.asarray(points, dtype=np.float32)
        if arr.ndim != 2 or arr.shape[1] not in (3, 4):
            raise ValueError(f"points must be (N, 3) or (N, 4), got {arr.shape}")
        if arr.shape[1] == 3:
            arr = np.concatenate([arr, np.zeros((len(arr), 1), np.float32)], axis=1)
        return filename or "scan.bin", np.ascontiguousarray(arr, dtype="<f4").tobytes()
    return filename or "scan", bytes(scan_bytes or b"")


def _clean(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


class _Requests:
    """Builds every request; the sync and async clients only send them."""

    @staticmethod
    def keyframe_meta(
        pose: Any,
        timestamp: float,
        robot_id: str,
        session_id: str,
        tags: list[str] | None,
        metadata: dict[str, Any] | None,
        fmt: str | None,
    ) -> dict[str, Any]:
        return _clean(
            {
                "pose": pose_dict(pose),
                "timestamp": timestamp,
                "robot_id": robot_id,
                "session_id": session_id,
                "tags": tags or [],
                "metadata": metadata or {},
                "format": fmt,
            }
        )

    @staticmethod
    def query_meta(
        k: int,
        session_id: str | None,
        timestamp: float | None,
        filters: dict[str, Any] | None,
        fmt: str | None,
        rerank: bool,
    ) -> dict[str, Any]:
        return _clean(
            {
                "k": k,
                "session_id": session_id,
                "timestamp": timestamp,
                "filters": filters or {},
                "rerank": rerank,
                "format": fmt,
            }
        )

    @staticmethod
    def multipart(meta: dict[str, Any], files: list[tuple[str, bytes]]) -> dict[str, Any]:
        return {"data": {"meta": json.dumps(meta)}, "files": [("scan", f) for f in files]}


# ------------------------------------------------------------------------------------------------- sync
class Client:
    """Synchronous client.

    Args:
        base_url: e.g. ``http://127.0.0.1:8000``.
        api_key: sent in the ``X-API-Key`` header.
        transport: an httpx transport (tests pass ``httpx.MockTransport`` or an ASGI transport).
    """

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {API_KEY_HEADER: api_key} if api_key else {}
        self._http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _call(self, method: str, url: str, **kw: Any) -> httpx.Response:
        try:
            response = self._http.request(method, url, **kw)
        except httpx.HTTPError as exc:
            raise TransportError(f"{method} {url}: {exc}") from exc
        _raise_for(response)
        return response

    # system
    def health(self) -> bool:
        return self._call("GET", "/healthz").json()["status"] == "ok"

    def ready(self) -> bool:
        try:
            return bool(self._call("GET", "/readyz").json()["ready"])
        except ServerError:
            return False

    def model_info(self) -> dict[str, Any]:
        return self._call("GET", "/v1/model").json()

    def create_api_key(self, name: str, role: str) -> str:
        """Returns the new secret (admin)."""
        return self._call("POST", "/v1/keys", json={"name": name, "role": role}).json()["key"]

    # maps
    def create_map(
        self,
        name: str,
        sensor: str | None = None,
        geometry: dict[str, Any] | None = None,
        index_kind: str = "flat",
        description: str = "",
        keep_range_images: bool = True,
        store_column_features: bool = True,
    ) -> MapInfo:
        body = _clean(
            {
                "name": name,
                "sensor": sensor,
                "geometry": geometry,
                "index_kind": index_kind,
                "description": description,
                "keep_range_images": keep_range_images,
                "store_column_features": store_column_features,
            }
        )
        return MapInfo.parse(self._call("POST", "/v1/maps", json=body).json())

    def get_map(self, name: str) -> MapInfo:
        return MapInfo.parse(self._call("GET", f"/v1/maps/{name}").json())

    def list_maps(self, page_size: int = 50) -> Iterator[MapInfo]:
        cursor = None
        while True:
            page = self._call("GET", "/v1/maps", params=_clean({"cursor": cursor, "limit": page_size})).json()
            yield from (MapInfo.parse(m) for m in page["items"])
            cursor = page["next_cursor"]
            if cursor is None:
                return

    def delete_map(self, name: str) -> None:
        self._call("DELETE", f"/v1/maps/{name}")

    def reembed(self, name: str) -> int:
        return self._call("POST", f"/v1/maps/{name}/reembed").json()["reembedded"]

    # keyframes
    def add_keyframe(
        self,
        map_name: str,
        pose: Any,
        points: np.ndarray | None = None,
        *,
        scan_bytes: bytes | None = None,
        filename: str | None = None,
        fmt: str | None = None,
        timestamp: float = 0.0,
        robot_id: str = "",
        session_id: str = "",
        tags: list[str] | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> Keyframe:
        meta = _Requests.keyframe_meta(pose, timestamp, robot_id, session_id, tags, metadata, fmt)
        files = [_scan_file(points, scan_bytes, filename)]
        return Keyframe.parse(
            self._call("POST", f"/v1/maps/{map_name}/keyframes", **_Requests.multipart(meta, files)).json()
        )

    def add_keyframes(self, map_name: str, items: list[dict[str, Any]]) -> list[Keyframe]:
        """``items``: dicts with ``points`` (N, 4) and ``pose`` plus optional timestamp, robot_id, session_id,
        tags, metadata. One all-or-nothing request."""
        metas = [
            _Requests.keyframe_meta(
                it["pose"],
                it.get("timestamp", 0.0),
                it.get("robot_id", ""),
                it.get("session_id", ""),
                it.get("tags"),
                it.get("metadata"),
                None,
            )
            for it in items
        ]
        files = [_scan_file(it["points"], None, None) for it in items]
        body = self._call(
            "POST", f"/v1/maps/{map_name}/keyframes/batch", **_Requests.multipart({"keyframes": metas}, files)
        ).json()
        return [Keyframe.parse(k) for k in body["items"]]

    def get_keyframe(self, map_name: str, keyframe_id: int) -> Keyframe:
        return Keyframe.parse(self._call("GET", f"/v1/maps/{map_name}/keyframes/{keyframe_id}").json())

    def list_keyframes(self, map_name: str, page_size: int = 100) -> Iterator[Keyframe]:
        cursor = None
        while True:
            page = self._call(
                "GET", f"/v1/maps/{map_name}/keyframes", params=_clean({"cursor": cursor, "limit": page_size})
            ).json()
            yield from (Keyframe.parse(k) for k in page["items"])
            cursor = page["next_cursor"]
            if cursor is None:
                return

    def delete_keyframe(self, map_name: str, keyframe_id: int) -> None:
        self._call("DELETE", f"/v1/maps/{map_name}/keyframes/{keyframe_id}")

    def list_closures(self, map_name: str, page_size: int = 100) -> Iterator[dict[str, Any]]:
        """The map's recorded loop closures, oldest first, as the API's ClosurePublic objects."""
        cursor = None
        while True:
            page = self._call(
                "GET", f"/v1/maps/{map_name}/closures", params=_clean({"cursor": cursor, "limit": page_size})
            ).json()
            yield from page["items"]
            cursor = page["next_cursor"]
            if cursor is None:
                return

    # queries
    def query(
        self,
        map_name: str,
        points: np.ndarray | None = None,
        *,
        k: int = 5,
        scan_bytes: bytes | None = None,
        filename: str | None = None,
        fmt: str | None = None,
        session_id: str | None = None,
        timestamp: float | None = None,
        filters: dict[str, Any] | None = None,
        rerank: bool = True,
    ) -> QueryResult:
        """Top-k places; ``rerank=False`` keeps the descriptor's order (see ``QueryResult.ranking``)."""
        meta = _Requests.query_meta(k, session_id, timestamp, filters, fmt, rerank)
        files = [_scan_file(points, scan_bytes, filename)]
        return QueryResult.parse(
            self._call("POST", f"/v1/maps/{map_name}/query", **_Requests.multipart(meta, files)).json()
        )

    def localize(
        self,
        map_name: str,
        pose: Any,
        points: np.ndarray | None = None,
        *,
        k: int = 5,
        add: bool = True,
        timestamp: float = 0.0,
        robot_id: str = "",
        session_id: str = "",
        filters: dict[str, Any] | None = None,
        metadata: dict[str, Any] | None = None,
        rerank: bool = True,
        scan_bytes: bytes | None = None,
        fmt: str | None = None,
    ) -> QueryResult:
        """Query, then (``add``) insert; the scan as ``points`` or as ``scan_bytes`` of format ``fmt`` (e.g. a
        ROS 2 PointCloud2 message as received, ``fmt="ros2_pointcloud2"``)."""
        meta = _Requests.keyframe_meta(pose, timestamp, robot_id, session_id, None, metadata, fmt)
        meta.update(k=k, filters=filters or {}, rerank=rerank)
        return QueryResult.parse(
            self._call(
                "POST",
                f"/v1/maps/{map_name}/localize",
                params={"add": str(add).lower()},
                **_Requests.multipart(meta, [_scan_file(points, scan_bytes, None)]),
            ).json()
        )

    def describe(self, points: np.ndarray, sensor: str | None = None) -> Descriptor:
        body = self._call(
            "POST",
            "/v1/descriptors",
            **_Requests.multipart(_clean({"sensor": sensor}), [_scan_file(points, None, None)]),
        ).json()
        return Descriptor(
            np.asarray(body["descriptor"], dtype=np.float32), body["model_checksum"], body["timings"]
        )

    # snapshots
    def snapshot(self, map_name: str) -> bytes:
        return self._call("GET", f"/v1/maps/{map_name}/snapshot").content

    def import_map(self, archive: bytes, name: str | None = None) -> MapInfo:
        return MapInfo.parse(
            self._call(
                "POST",
                "/v1/maps/import",
                params=_clean({"name": name}),
                content=archive,
                headers={"content-type": "application/gzip"},
            ).json()
        )


# ------------------------------------------------------------------------------------------------- async
class AsyncClient:
    """The asynchronous twin of :class:`Client` (the calls a robot makes in a loop)."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        headers = {API_KEY_HEADER: api_key} if api_key else {}
        self._http = httpx.AsyncClient(
            base_url=base_url, headers=headers, timeout=timeout, transport=transport
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _call(self, method: str, url: str, **kw: Any) -> httpx.Response:
        try:
            response = await self._http.request(method, url, **kw)
        except httpx.HTTPError as exc:
            raise TransportError(f"{method} {url}: {exc}") from exc
        _raise_for(response)
        return response

    async def health(self) -> bool:
        return (await self._call("GET", "/healthz")).json()["status"] == "ok"

    async def get_map(self, name: str) -> MapInfo:
        return MapInfo.parse((await self._call("GET", f"/v1/maps/{name}")).json())

    async def list_maps(self, page_size: int = 50) -> AsyncIterator[MapInfo]:
        cursor = None
        while True:
            page = (
                await self._call("GET", "/v1/maps", params=_clean({"cursor": cursor, "limit": page_size}))
            ).json()
            for m in page["items"]:
                yield MapInfo.parse(m)
            cursor = page["next_cursor"]
            if cursor is None:
                return

    async def add_keyframe(
        self,
        map_name: str,
        pose: Any,
        points: np.ndarray,
        *,
        timestamp: float = 0.0,
        robot_id: str = "",
        session_id: str = "",
        tags: list[str] | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> Keyframe:
        meta = _Requests.keyframe_meta(pose, timestamp, robot_id, session_id, tags, metadata, None)
        response = await self._call(
            "POST",
            f"/v1/maps/{map_name}/keyframes",
            **_Requests.multipart(meta, [_scan_file(points, None, None)]),
        )
        return Keyframe.parse(response.json())

    async def query(
        self,
        map_name: str,
        points: np.ndarray,
        *,
        k: int = 5,
        session_id: str | None = None,
        timestamp: float | None = None,
        filters: dict[str, Any] | None = None,
        rerank: bool = True,
    ) -> QueryResult:
        meta = _Requests.query_meta(k, session_id, timestamp, filters, None, rerank)
        response = await self._call(
            "POST",
            f"/v1/maps/{map_name}/query",
            **_Requests.multipart(meta, [_scan_file(points, None, None)]),
        )
        return QueryResult.parse(response.json())

    async def localize(
        self,
        map_name: str,
        pose: Any,
        points: np.ndarray,
        *,
        k: int = 5,
        add: bool = True,
        timestamp: float = 0.0,
        robot_id: str = "",
        session_id: str = "",
        filters: dict[str, Any] | None = None,
        rerank: bool = True,
    ) -> QueryResult:
        meta = _Requests.keyframe_meta(pose, timestamp, robot_id, session_id, None, None, None)
        meta.update(k=k, filters=filters or {}, rerank=rerank)
        response = await self._call(
            "POST",
            f"/v1/maps/{map_name}/localize",
            params={"add": str(add).lower()},
            **_Requests.multipart(meta, [_scan_file(points, None, None)]),
        )
        return QueryResult.parse(response.json())
