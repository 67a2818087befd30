"""Maps: lookup by name, the map's index, the model check, sensor geometry checks and the public shape."""

from __future__ import annotations

import numpy as np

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
    """Refuse a geometry that cannot be resampled onto the model's input: larger than
    ``MAX_SENSOR_PIXELS`` or seeing none of the model's rows. A geometry of another image size is
    resampled onto the model's rows and columns (``model.canonical``, see ``image_spec``)."""
    from model.canonical import MAX_SENSOR_PIXELS, shares_rows

    if spec.shape == state.model.spec.shape:
        return
    if spec.beams * spec.width > MAX_SENSOR_PIXELS:
        raise ApiError(422, "geometry_mismatch",
                       f"the sensor makes {spec.beams}x{spec.width} range images, more than the "
                       f"{MAX_SENSOR_PIXELS} pixels resampled onto the model's input")
    if not shares_rows(spec, state.model.spec):
        raise ApiError(422, "geometry_mismatch",
                       f"the sensor's field of view (+{spec.fov_up_deg} to -{spec.fov_down_deg} deg) misses "
                       f"every row of the model's input (+{state.model.spec.fov_up_deg} to "
                       f"-{state.model.spec.fov_down_deg} deg); pick a matching geometry")


def image_spec(state: ServiceState, spec: LidarSpec) -> LidarSpec:
    """Geometry of the range images kept and compared for a map of sensor ``spec``: its own when it makes
    the model's image size (projected as given), else the model's (resampled by ``model.canonical``)."""
    return spec if spec.shape == state.model.spec.shape else state.model.spec


def model_image(state: ServiceState, img: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """A sensor's range image as the model's input (unchanged when it has the model's size)."""
    if spec.shape == state.model.spec.shape:
        return img
    from model.canonical import resample_range_image

    return resample_range_image(img, spec, state.model.spec)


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
