"""The simulator end to end: determinism, revisits, movables between visits, KITTI round trip, CLI."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from model.datasets import KittiSequence
from model.range_image import project
from sim.movables import MovablesConfig
from sim.plan import plan_sequence, scan_frame
from sim.presets import (
    PRESET_NAMES,
    REVISIT_EXCLUDE_M,
    REVISIT_RADIUS,
    SPARSE_FRAME_STEP,
    SequenceConfig,
    get_sim_preset,
)
from sim.sensor import Lidar
from sim.trajectory import RouteConfig, drive, revisits
from sim.world import generate_town

REAL_SCAN = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-real" / "000015.bin"


@pytest.fixture(scope="module")
def tiny_cfg() -> SequenceConfig:
    return get_sim_preset("tiny")[0]


@pytest.fixture(scope="module")
def tiny_out(tmp_path_factory) -> Path:
    """The tiny preset written once through the real command line."""
    from service.cli import app

    out = tmp_path_factory.mktemp("sim_tiny")
    result = CliRunner().invoke(app, ["sim", "--preset", "tiny", "--seed", "3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "sequence 00:" in result.output
    return out


def test_same_seed_same_world_and_scans(tiny_cfg):
    a, b = plan_sequence(tiny_cfg, 5), plan_sequence(tiny_cfg, 5)
    for pa, pb in zip(a.town.scene.kinds(), b.town.scene.kinds(), strict=True):
        np.testing.assert_array_equal(pa.params, pb.params)
    np.testing.assert_array_equal(a.poses(), b.poses())
    lidar = Lidar(tiny_cfg.sensor)
    scan_a, _ = scan_frame(a, lidar, 4)
    scan_b, _ = scan_frame(b, lidar, 4)
    assert scan_a.tobytes() == scan_b.tobytes()
    other = plan_sequence(tiny_cfg, 6)
    assert other.town.scene.boxes.params.shape != a.town.scene.boxes.params.shape or not np.array_equal(
        other.town.scene.boxes.params, a.town.scene.boxes.params)
    assert not np.allclose(other.poses()[:5], a.poses()[:5])


def test_scan_is_a_plausible_hdl64e_scan(tiny_cfg):
    plan = plan_sequence(tiny_cfg, 0)
    lidar = Lidar(tiny_cfg.sensor)
    points, stats = scan_frame(plan, lidar, 0)
    assert points.dtype == np.float32 and points.shape[1] == 4
    r = np.linalg.norm(points[:, :3], axis=1)
    assert r.max() <= tiny_cfg.sensor.max_range + 0.2
    assert points[:, 3].min() >= 0.0 and points[:, 3].max() <= 1.0
    img = project(points, lidar.spec).range
    # Every row of the preset receives points (uniform layout on the row centres).
    assert ((img > 0).mean(axis=1) > 0.2).all()
    assert stats["movable_points"] <= len(points)


def test_demo_has_revisits_in_both_directions():
    plan = plan_sequence(get_sim_preset("demo")[0], 0)
    traj = plan.traj
    assert 200 <= len(traj) <= 450
    of, rev = revisits(traj.xy, traj.yaw, traj.s, REVISIT_RADIUS, REVISIT_EXCLUDE_M)
    same = (of >= 0) & ~rev
    assert same.mean() > 0.2 and rev.mean() > 0.2
    # Frames are about 2 m apart in the demo and their headings follow the road.
    steps = np.linalg.norm(np.diff(traj.xy, axis=0), axis=1)
    assert 1.2 < np.median(steps) < 2.6


def test_sparse_train_preset_is_the_train_split_at_a_third_of_the_rate():
    """Same speeds and traffic per second, frames three times further apart, and towns of its own."""
    dense, sparse = get_sim_preset("train"), get_sim_preset("train_sparse")
    assert [c.name for c in sparse] == [c.name for c in dense]
    d_plan, s_plan = plan_sequence(dense[0], 0), plan_sequence(sparse[0], 0)
    k = SPARSE_FRAME_STEP
    assert s_plan.traj.frame_dt == pytest.approx(k * d_plan.traj.frame_dt)
    d_step = np.median(np.linalg.norm(np.diff(d_plan.traj.xy, axis=0), axis=1))
    s_step = np.median(np.linalg.norm(np.diff(s_plan.traj.xy, axis=0), axis=1))
    low, high = dense[0].route.speed  # metres per frame at 10 Hz
    assert low <= d_step <= high
    assert k * low <= s_step <= k * high
    # Traffic per second (and per metre) stays the train split's.
    for d, sp in zip(dense, sparse, strict=True):
        assert np.allclose(np.array(sp.movables.agents_per_100_frames) / sp.route.frame_dt,
                           np.array(d.movables.agents_per_100_frames) / d.route.frame_dt)
        assert sp.movables.density == d.movables.density
    # Different towns from every benchmark split (and from each other), whatever the seed: a town's seed
    # is town_seed + 1000 * seed (sim.plan.plan_sequence), so town_seed mod 1000 must differ.
    seeds = {c.town_seed % 1000 for p in ("train", "val", "test") for c in get_sim_preset(p)}
    assert not seeds & {c.town_seed % 1000 for c in sparse}
    assert len({c.town_seed % 1000 for c in sparse}) == len(sparse)
    assert not np.array_equal(s_plan.town.scene.ground.gx, d_plan.town.scene.ground.gx)


def test_val_city_preset_is_the_test_sequence_in_other_towns():
    """Validation drawn like the test split: same town kind, route, traffic and sensor; its own towns."""
    (test,), (val,) = get_sim_preset("test"), get_sim_preset("val_city")
    assert replace(val, town_seed=test.town_seed, seed_offset=test.seed_offset) == test
    others = {c.town_seed % 1000 for p in PRESET_NAMES if p != "val_city" for c in get_sim_preset(p)}
    assert val.town_seed % 1000 not in others
    offsets = {c.seed_offset for p in PRESET_NAMES if p != "val_city" for c in get_sim_preset(p)}
    assert val.seed_offset not in offsets
    t_plan, v_plan = plan_sequence(test, 0), plan_sequence(val, 0)
    assert not np.array_equal(t_plan.town.scene.ground.gx, v_plan.town.scene.ground.gx)


def test_excursion_route_and_unknown_leg(tiny_cfg):
    town = generate_town(tiny_cfg.town, 1)
    traj = drive(town, RouteConfig(legs=("excursion",), excursion_length=150.0), 0)
    assert traj.s[-1] >= 150.0
    # An excursion ends back where it started (the loop's first corner).
    assert np.linalg.norm(traj.xy[-1] - traj.xy[0]) < 15.0
    with pytest.raises(ValueError, match="unknown leg kind"):
        drive(town, RouteConfig(legs=("teleport",)), 0)
    with pytest.raises(ValueError, match="does not fit"):
        drive(town, RouteConfig(loop_blocks=(9, 1)), 0)


def test_movables_differ_between_visits_and_agree_within_one():
    cfg = get_sim_preset("demo")[0]
    plan = plan_sequence(cfg, 0)
    traj, mov = plan.traj, plan.movables
    of, _ = revisits(traj.xy, traj.yaw, traj.s, REVISIT_RADIUS, REVISIT_EXCLUDE_M)
    later = int(np.nonzero((of >= 0) & (traj.leg != traj.leg[np.maximum(of, 0)]))[0][0])
    earlier = int(of[later])
    assert traj.leg[later] != traj.leg[earlier]

    def parked_near(i: int) -> set[int]:
        scene, _ = mov.frame(i, 40.0)
        ids = set(scene.boxes.obj.tolist())
        return {k for k in ids if k < 1_000_000}

    assert parked_near(earlier) != parked_near(later)
    # Within one visit the same car stays in the same place: consecutive frames share parked cars.
    a, b = mov.frame(earlier, 40.0)[0], mov.frame(earlier + 1, 40.0)[0]
    common = set(a.boxes.obj.tolist()) & set(b.boxes.obj.tolist())
    common = {k for k in common if k < 1_000_000}
    assert common
    for k in common:
        np.testing.assert_array_equal(a.boxes.params[a.boxes.obj == k], b.boxes.params[b.boxes.obj == k])
    # Density 0 removes every movable.
    empty = plan_sequence(SequenceConfig("00", cfg.town, cfg.route, MovablesConfig(density=0.0), cfg.sensor,
                                         cfg.town_seed), 0)
    assert empty.movables.frame(earlier, 80.0)[1] == 0


def test_round_trip_through_kitti_reader(tiny_out, tiny_cfg):
    seq = KittiSequence(tiny_out / "sequences" / "00")
    plan = plan_sequence(tiny_cfg, 3)
    assert len(seq) == len(plan.traj) >= 30
    # poses.txt holds camera poses; the reader's Tr^-1 P Tr gives back the true LiDAR poses.
    np.testing.assert_allclose(seq.poses, plan.poses(), atol=1e-6)
    assert not np.allclose(seq.tr, np.eye(4))
    frame = seq[7]
    expected, stats = scan_frame(plan, Lidar(tiny_cfg.sensor), 7)
    np.testing.assert_array_equal(frame.points, expected)
    assert frame.timestamp == pytest.approx(0.7)
    meta = json.loads((tiny_out / "sequences" / "00" / "sim_meta.json").read_text())
    assert meta["frames"]["movables"][7] == stats["movables"]
    assert len(seq.frame_meta("visit")) == len(seq)
    assert set(seq.frame_meta("visit").tolist()) == {0, 1}
    assert meta["summary"]["frames"] == len(seq)


def test_cli_rejects_unknown_preset(tmp_path):
    from service.cli import app

    result = CliRunner().invoke(app, ["sim", "--preset", "huge", "--out", str(tmp_path)])
    assert result.exit_code != 0
    assert "unknown preset" in result.output
    with pytest.raises(KeyError, match="known: tiny"):
        get_sim_preset("huge")


@pytest.mark.slow
@pytest.mark.skipif(not REAL_SCAN.is_file(), reason="the real KITTI scan lives in ../shared, absent here")
def test_benchmark_sensor_resembles_the_real_kitti_scan():
    """Loose realism bounds of the benchmark sensor against KITTI 000015."""
    from model.formats import read_kitti_bin

    real = read_kitti_bin(REAL_SCAN)
    cfg = get_sim_preset("test")[0]
    plan = plan_sequence(cfg, 0)
    sim, _ = scan_frame(plan, Lidar(cfg.sensor), 300)
    assert 0.7 < len(sim) / len(real) < 1.3
    med_real, med_sim = (np.median(np.linalg.norm(p[:, :3], axis=1)) for p in (real, sim))
    assert 0.6 < med_sim / med_real < 1.5
    assert abs(sim[:, 3].mean() - real[:, 3].mean()) < 0.1


def test_world_along_an_external_kitti_trajectory(tiny_out, tiny_cfg, tmp_path):
    """`--trajectory`: the tiny run's own poses.txt/calib.txt drive a new world; poses come back exact."""
    from service.cli import app

    src = tiny_out / "sequences" / "00"
    result = CliRunner().invoke(app, ["sim", "--preset", "tiny", "--seed", "1", "--out", str(tmp_path),
                                      "--trajectory", str(src)])
    assert result.exit_code == 0, result.output
    original, rebuilt = KittiSequence(src), KittiSequence(tmp_path / "sequences" / "00")
    assert len(rebuilt) == len(original)
    np.testing.assert_allclose(rebuilt.poses, original.poses, atol=1e-6)
    # The world along the path has solids: scans hit more than the ground.
    points = rebuilt[5].points
    assert (points[:, 2] > 0.5).sum() > 500
    # The reverse loop is a revisit, so it gets its own visit id (and its own parked cars).
    assert len(set(rebuilt.frame_meta("visit").tolist())) >= 2


def test_density_zero_gives_a_static_world(tmp_path):
    from sim.generate import generate_preset

    metas = generate_preset("tiny", 0, tmp_path, show_progress=False, density=0.0)
    assert sum(metas[0]["frames"]["movables"]) == 0
    assert sum(metas[0]["frames"]["movable_points"]) == 0
    assert metas[0]["config"]["movables"]["density"] == 0.0
    with pytest.raises(ValueError, match="density"):
        generate_preset("tiny", 0, tmp_path, show_progress=False, density=-1.0)


def test_sensor_option_sees_the_same_world_with_another_sensor(tmp_path):
    """`--sensor VLP-16`: the same poses, the VLP-16's 16 beams within +-15 deg instead of 64 to -25 deg."""
    from service.cli import app

    result = CliRunner().invoke(app, ["sim", "--preset", "tiny", "--out", str(tmp_path / "vlp"),
                                      "--sensor", "VLP-16"])
    assert result.exit_code == 0, result.output
    vlp = KittiSequence(tmp_path / "vlp" / "sequences" / "00")
    from sim.generate import generate_preset

    metas = generate_preset("tiny", 0, tmp_path / "hdl", show_progress=False)
    hdl = KittiSequence(tmp_path / "hdl" / "sequences" / "00")
    np.testing.assert_allclose(vlp.poses, hdl.poses)
    assert metas[0]["config"]["sensor"]["preset"] != "VLP-16"

    def elevations_deg(points: np.ndarray) -> np.ndarray:
        far = points[np.linalg.norm(points[:, :3], axis=1) > 2.0]
        return np.degrees(np.arctan2(far[:, 2], np.linalg.norm(far[:, :2], axis=1)))

    up = elevations_deg(vlp[5].points)
    assert up.min() > -16.0 and up.max() < 16.0
    assert elevations_deg(hdl[5].points).min() < -20.0
    bad = CliRunner().invoke(app, ["sim", "--preset", "tiny", "--out", str(tmp_path / "x"),
                                   "--sensor", "X-1"])
    assert bad.exit_code != 0 and "unknown sensor" in bad.output


def test_external_trajectory_validates():
    from sim.external import plan_external

    with pytest.raises(ValueError, match="need"):
        plan_external(np.eye(4)[None], get_sim_preset("tiny")[0], 0)


def test_agents_never_overlap_the_ego_car():
    """Lead cars keep their minimum gap, oncoming cars and pedestrians stay out of the ego lane's car."""
    plan = plan_sequence(get_sim_preset("demo")[0], 0)
    mov, traj = plan.movables, plan.traj
    assert {a.kind for a in mov.agents} == {"lead_car", "oncoming_car", "pedestrian"}
    closest = {}
    for a in mov.agents:
        for i in range(a.frame0, min(a.frame0 + a.frames, len(traj))):
            pose = mov._agent_pose(a, i)
            if pose is not None:
                d = float(np.linalg.norm(pose[0] - traj.xy[i]))
                closest[a.kind] = min(closest.get(a.kind, np.inf), d)
    # 8 m ahead along the path; the chord is shorter only where the path turns back on itself (the U-turn
    # between a loop and the reverse loop), where it is still clear of the ego car (4.6 m long).
    assert closest["lead_car"] >= 4.0
    assert closest["oncoming_car"] > 2.5
    assert closest["pedestrian"] > 2.5


@pytest.mark.slow
def test_plots_write_pngs(tiny_cfg, tmp_path):
    from sim.plots import plot_frame_movables, plot_world

    plan = plan_sequence(tiny_cfg, 0)
    world = plot_world(plan, tmp_path / "world.png")
    frame = plot_frame_movables(plan, Lidar(tiny_cfg.sensor), 3, tmp_path / "frame.png")
    for path in (world, frame):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 10_000


def test_cli_sim_help_names_every_preset() -> None:
    """The CLI keeps its own copy of the preset names (so that ``--help`` does not import the simulator)."""
    import inspect
    import re

    from service.cli import sim

    help_text = inspect.signature(sim).parameters["preset"].default.help
    assert set(re.split(r", | or ", help_text)) == set(PRESET_NAMES)
