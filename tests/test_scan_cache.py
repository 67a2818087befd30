"""The range-image cache under concurrent builders: two writers of the same sequence must both succeed."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from model.files import writer_tmp
from model.range_image import LidarSpec

SMALL_LIDAR = LidarSpec.from_dict({"name": "small", "beams": 16, "width": 120, "fov_up_deg": 3.0,
                                   "fov_down_deg": 25.0, "max_range": 80.0})


@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from model.scan_cache import find_sequences
    from sim.generate import generate_preset

    out = tmp_path_factory.mktemp("tiny")
    generate_preset("tiny", 0, out, show_progress=False)
    return find_sequences(out)[0]


def test_writer_tmp_names_are_unique_and_keep_the_suffix(tmp_path: Path) -> None:
    a, b = writer_tmp(tmp_path / "gt.npz"), writer_tmp(tmp_path / "gt.npz")
    assert a != b and a.parent == tmp_path and a.suffix == ".npz" and a.name.startswith("gt.")


def test_two_concurrent_builders_of_one_cache_both_succeed(tiny_sequence: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    # Two builders writing one ranges.npy.tmp made the slower one's rename fail: each needs its own temp.
    from model import scan_cache

    both_writing = threading.Barrier(2, timeout=60)
    first_call = threading.local()
    real_project = scan_cache.project

    def project_after_both_started(points: np.ndarray, spec: LidarSpec):
        if not getattr(first_call, "done", False):  # each builder has opened its output: wait for the other
            first_call.done = True
            both_writing.wait()
        return real_project(points, spec)

    monkeypatch.setattr(scan_cache, "project", project_after_both_started)
    results: list[np.ndarray] = []
    errors: list[BaseException] = []

    def build() -> None:
        try:
            seq = scan_cache.cache_sequence(tiny_sequence, SMALL_LIDAR, tmp_path, progress=False)
            results.append(np.asarray(seq.ranges))
        except BaseException as exc:  # noqa: BLE001 - the test reports whatever a builder raised
            errors.append(exc)

    threads = [threading.Thread(target=build) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    assert len(results) == 2
    np.testing.assert_array_equal(results[0], results[1])
    (cache_dir,) = tmp_path.iterdir()
    assert not list(cache_dir.glob("*.tmp*")), "temporary files left behind"
    again = scan_cache.cache_sequence(tiny_sequence, SMALL_LIDAR, tmp_path, progress=False)
    np.testing.assert_array_equal(np.asarray(again.ranges), results[0])


def test_a_sensor_of_another_image_size_is_cached_as_the_service_feeds_it(tiny_sequence: Path,
                                                                         tmp_path: Path) -> None:
    # cctnet eval --lidar VLP-16 on a 64-row model: each scan projected with the sensor's geometry, then
    # resampled onto the model's rows (service.maps.model_image), cached apart from the direct projection.
    from model.canonical import canonical_range_image
    from model.datasets import KittiSequence
    from model.range_image import get_preset
    from model.scan_cache import cache_sequence

    model_spec, sensor = get_preset("HDL-64E"), get_preset("VLP-16")
    seq = cache_sequence(tiny_sequence, model_spec, tmp_path, progress=False, sensor=sensor)
    direct = cache_sequence(tiny_sequence, model_spec, tmp_path, progress=False)
    assert seq.spec == model_spec and seq.ranges.shape == direct.ranges.shape
    assert len(list(tmp_path.iterdir())) == 2, "the sensor's images must not share the direct cache"
    scans = KittiSequence(tiny_sequence)
    for i in (0, len(scans) - 1):
        want = canonical_range_image(scans[i].points, sensor, model_spec).astype(np.float16)
        np.testing.assert_array_equal(np.asarray(seq.ranges[i]), want)
    # a 16-beam sensor fills a fraction of the 64 rows that the direct projection fills
    assert (np.asarray(seq.ranges) > 0).mean() < (np.asarray(direct.ranges) > 0).mean()
    again = cache_sequence(tiny_sequence, model_spec, tmp_path, progress=False, sensor=sensor)
    np.testing.assert_array_equal(np.asarray(again.ranges), np.asarray(seq.ranges))


def test_a_sensor_of_the_cached_image_size_is_refused(tiny_sequence: Path, tmp_path: Path) -> None:
    from model.scan_cache import cache_sequence

    with pytest.raises(ValueError, match="directly"):
        cache_sequence(tiny_sequence, SMALL_LIDAR, tmp_path, progress=False, sensor=SMALL_LIDAR)
