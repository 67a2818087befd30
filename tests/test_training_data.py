"""The training-data recipe: the kitti_like_sparse preset and scripts/make_training_data.sh."""

from __future__ import annotations

import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

from sim.presets import PRESET_NAMES, SPARSE_FRAME_STEP, get_sim_preset


def test_kitti_like_sparse_is_kitti_like_at_a_third_of_the_rate_in_its_own_towns() -> None:
    (dense,), (sparse,) = get_sim_preset("kitti_like"), get_sim_preset("kitti_like_sparse")
    assert sparse.route.frame_dt == pytest.approx(dense.route.frame_dt * SPARSE_FRAME_STEP)
    assert sparse.route.speed == pytest.approx(tuple(v * SPARSE_FRAME_STEP for v in dense.route.speed))
    assert (sparse.town, sparse.sensor) == (dense.town, dense.sensor)
    same = replace(sparse, route=dense.route, movables=dense.movables, town_seed=dense.town_seed,
                   seed_offset=dense.seed_offset)
    assert same == dense
    others = {c.town_seed % 1000 for p in PRESET_NAMES if p != "kitti_like_sparse" for c in get_sim_preset(p)}
    assert sparse.town_seed % 1000 not in others


def test_make_training_data_script_parses_and_refuses_unknown_splits(tmp_path: Path) -> None:
    script = Path(__file__).resolve().parents[1] / "scripts" / "make_training_data.sh"
    subprocess.run(["bash", "-n", str(script)], check=True)
    bad = subprocess.run(["bash", str(script), str(tmp_path), "nonsense"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown split" in bad.stderr
    linked = subprocess.run(["bash", str(script), str(tmp_path), "link"], capture_output=True, text=True,
                            check=True)
    assert "val: 0 of 2 worlds linked" in linked.stdout  # nothing generated yet: empty splits
    assert "val_more: 0 of 4 worlds linked" in linked.stdout
    assert "train_dense: 0 of 10 worlds linked" in linked.stdout
    assert "val_OS0-64: 0 of 2 worlds linked" in linked.stdout  # the wide-field splits are relinked too
    assert "train_OS0-64: 0 of 10 worlds linked" in linked.stdout
