"""Maps: lookup by name, the map's index, the model check, sensor geometry checks and the public shape."""

from __future__ import annotations

from model.range_image import LidarSpec, get_preset
from service.errors import ApiError
from service.index import MapIndex
from service.schemas import LidarGeometry, MapPublic, MapStats
from service.state import ServiceState
from service.store.base import MapRecord


def spec_of(record: MapRecord) -> LidarSpec:
    return LidarSpec.from_dict(record.geometry)


def needs_reembed(state: ServiceState, record: MapRecord) -> bool:
    return record.model_checksum != state.model.checksum


def get_map(state: ServiceState, name: str) -> MapRecord:
    record = state.store.get_map(name)
    if record is None:
        raise ApiError(404, "map_not_found", f"no map named {name!r}")
    return record


def get_index(state: ServiceState, record: MapRecord) -> MapIndex:
    index = state.indexes.get(record.id)
    if index is None:  # every map is indexed at start-up and creation: it was deleted under this request
        raise ApiError(404, "map_not_found", f"map {record.name!r} was deleted")
    return index


def require_current(state: ServiceState, record: MapRecord) -> None:
    if needs_reembed(state, record):
        raise ApiError(409, "map_needs_reembed",
                       f"map {record.name!r} was embedded by model {record.model_checksum[:12]}, the service "
                       f"runs {state.model.checksum[:12]}; POST /v1/maps/{record.name}/reembed first")


def map_public(state: ServiceState, record: MapRecord) -> MapPublic:
    count, size = state.store.map_stats(record.id)
    return MapPublic(name=record.name, geometry=LidarGeometry(**record.geometry),
                     index_kind=record.index_kind,
                     description=record.description, keep_range_images=record.keep_range_images,
                     store_column_features=record.store_column_features,
                     created_at=record.created_at, model_checksum=record.model_checksum,
                     needs_reembed=needs_reembed(state, record), stats=MapStats(keyframes=count, bytes=size))


def check_geometry(state: ServiceState, spec: LidarSpec) -> None:
    want = (int(state.model.config.height), int(state.model.config.width))
    if spec.shape != want:
        raise ApiError(422, "geometry_mismatch",
                       f"the sensor makes {spec.beams}x{spec.width} range images, the model takes "
                       f"{want[0]}x{want[1]}; pick a matching geometry")


def spec_from(sensor: str | None, geometry: LidarGeometry | None, default: LidarSpec) -> LidarSpec:
    """A preset, an explicit geometry, or ``default``."""
    if sensor is not None and geometry is not None:
        raise ApiError(422, "validation_error", "give either sensor (a preset) or geometry, not both")
    if geometry is not None:
        try:
            return LidarSpec(**geometry.model_dump())
        except ValueError as exc:
            raise ApiError(422, "bad_geometry", str(exc)) from exc
    if sensor is not None:
        try:
            return get_preset(sensor)
        except KeyError as exc:
            raise ApiError(422, "unknown_sensor", str(exc.args[0])) from exc
    return default
