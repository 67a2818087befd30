"""Verified overlap (model/verify.py): Over() of the raised pixels under a registration's pose."""

from __future__ import annotations

import numpy as np
import pytest

from model.bev import BevConfig, BevMatch, occupancy, raised_points, register
from model.overlap import OverlapComputer
from model.range_image import PRESETS, project
from model.verify import raised_only, verified_overlaps
from tests.scenes import SENSOR_HEIGHT_M, rotate_z, scene_points

SPEC = PRESETS["HDL-64E"]


def _seen_from(world: np.ndarray, yaw_deg: float, shift_xy: tuple[float, float]) -> np.ndarray:
    """The range image of a sensor for which the world looks turned by yaw_deg, then shifted."""
    return project(rotate_z(world, yaw_deg) + np.array([*shift_xy, 0.0]), SPEC).range


def _match(yaw_deg: float, shift_xy: tuple[float, float]) -> BevMatch:
    return BevMatch(np.ones(1), np.array([yaw_deg]), np.array([shift_xy], dtype=np.float64))


def test_the_true_pose_verifies_and_a_wrong_one_does_not() -> None:
    world = scene_points(SPEC)
    query = project(world, SPEC).range
    candidate = _seen_from(world, 30.0, (3.0, -2.0))
    right = verified_overlaps(query, candidate[None], _match(30.0, (3.0, -2.0)), SPEC)[0]
    off = verified_overlaps(query, candidate[None], _match(30.0, (9.0, -2.0)), SPEC)[0]
    turned = verified_overlaps(query, candidate[None], _match(60.0, (3.0, -2.0)), SPEC)[0]
    assert right > 0.9
    assert off < right - 0.3 and turned < right - 0.3


def test_the_registration_s_own_pose_verifies_the_same_place() -> None:
    world = scene_points(SPEC)
    query = project(world, SPEC).range
    same = _seen_from(world, -50.0, (4.0, 6.0))
    other = project(scene_points(SPEC, seed=3), SPEC).range
    config = BevConfig()
    grids = np.stack([occupancy(raised_points(image, SPEC), config) for image in (same, other)])
    match = register(raised_points(query, SPEC), grids, config)
    verified = verified_overlaps(query, np.stack([same, other]), match, SPEC)
    assert verified[0] > 0.5 > verified[1] + 0.2


def test_flat_ground_does_not_verify() -> None:
    # only the ground of the yard: Over() of whole images is high under any level pose, the raised pixels'
    # is 0 because there are none
    world = scene_points(SPEC)
    ground = world[world[:, 2] < -SENSOR_HEIGHT_M + 0.05]
    query = project(ground, SPEC).range
    moved = project(ground + np.array([10.0, 0.0, 0.0]), SPEC).range
    transform = np.eye(4)[None].copy()
    whole = OverlapComputer(SPEC).under_transforms(query, moved[None], transform)[0]
    assert whole > 0.5
    assert verified_overlaps(query, moved[None], _match(0.0, (0.0, 0.0)), SPEC)[0] == 0.0
    assert np.all(raised_only(query, SPEC) == -1.0)


def test_bad_input_is_refused() -> None:
    image = project(scene_points(SPEC), SPEC).range
    with pytest.raises(ValueError, match="registrations"):
        verified_overlaps(image, np.stack([image, image]), _match(0.0, (0.0, 0.0)), SPEC)
    assert verified_overlaps(image, np.zeros((0, *SPEC.shape), np.float32),
                             BevMatch(np.zeros(0), np.zeros(0), np.zeros((0, 2))), SPEC).shape == (0,)
