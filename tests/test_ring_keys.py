"""The query's ring key (model.recognition.candidates) is Scan Context's."""

import numpy as np

from model.baselines.scan_context import ScanContext
from model.range_image import PRESETS, project
from model.recognition.candidates import query_ring_key
from tests.scenes import scene_points

SPEC = PRESETS["VLP-16"]


def test_query_ring_key_is_scan_contexts() -> None:
    images = [project(scene_points(SPEC, seed=s), SPEC).range for s in range(2)]
    expected = ScanContext(SPEC).ring_keys(np.stack(images))
    for image, key in zip(images, expected, strict=True):
        np.testing.assert_allclose(query_ring_key(image, SPEC), key, rtol=1e-12)
