"""The diagnostic scripts' pure parts."""

import json
from pathlib import Path

import numpy as np
import pytest

from scripts.overlap_vs_distance import without_ground


def test_without_ground_removes_exactly_the_low_pixels() -> None:
    elevations = np.array([10.0, 0.0, -10.0, -30.0])  # rows, degrees
    ranges = np.array([[5.0, -1.0], [5.0, 5.0], [5.0, 12.0], [2.0, 5.0]], dtype=np.float32)
    out = without_ground(ranges, elevations, below_z=-1.4)
    # heights r * sin(elev): row 2: -0.87 / -2.08 m, row 3: -1.0 / -2.5 m
    expected = np.array([[5.0, -1.0], [5.0, 5.0], [5.0, -1.0], [2.0, -1.0]], dtype=np.float32)
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(ranges[2], [5.0, 12.0])  # the input is not modified


def test_yaw_flip_study_correlation_peaks_at_the_roll() -> None:
    from model.rerank import COLUMN_POOL
    from scripts.yaw_flip_study import best_near, correlation_curve

    rng = np.random.default_rng(3)
    image = rng.uniform(2.0, 60.0, size=(64, 900)).astype(np.float32)
    shift = 7
    curve = correlation_curve(np.roll(image, COLUMN_POOL * shift, axis=1), image)
    peak = (-shift) % len(curve)  # model.yaw's convention: c[s] = <q[u], r[u + s]>
    assert int(np.argmax(curve)) == peak
    assert curve[peak] == pytest.approx(1.0, abs=1e-5)
    assert best_near(curve, peak + 2, 2) == curve.max()  # the window includes its ends
    assert best_near(curve, 0, shift) == curve.max()  # and wraps around
    assert best_near(curve, len(curve) // 2, 2) < 0.5


def test_rerank_misses_heading_is_the_yaw_of_the_pose() -> None:
    from scripts.rerank_misses import heading_deg

    poses = np.stack([np.eye(4)] * 3)
    for k, yaw in enumerate((0.0, 90.0, -135.0)):
        c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        poses[k, :2, :2] = [[c, -s], [s, c]]
    np.testing.assert_allclose(heading_deg(poses), [0.0, 90.0, -135.0], atol=1e-9)


def test_rerank_misses_in_query_frame_is_ahead_and_left() -> None:
    from scripts.rerank_misses import in_query_frame

    pose = np.eye(4)
    pose[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # heading +y (90 deg)
    pose[:2, 3] = [10.0, 5.0]
    np.testing.assert_allclose(in_query_frame(pose, np.array([10.0, 8.0])), [3.0, 0.0], atol=1e-12)  # ahead
    np.testing.assert_allclose(in_query_frame(pose, np.array([8.0, 5.0])), [0.0, 2.0], atol=1e-12)  # left


def test_rerank_misses_moved_view_of_zero_is_the_scan_and_a_move_matches_the_moved_scan() -> None:
    from model.range_image import LidarSpec, project
    from scripts.rerank_misses import moved_views

    spec = LidarSpec("toy", beams=16, width=180, fov_up_deg=2.0, fov_down_deg=24.0, max_range=80.0)
    angles = np.linspace(0.0, 2 * np.pi, 20000, endpoint=False)
    heights = np.tile(np.linspace(-2.0, 3.0, 20), 1000)
    wall = np.stack([20 * np.cos(angles), 20 * np.sin(angles), heights], axis=1)  # a round wall, 20 m
    image = project(wall, spec).range
    views = moved_views(image, spec, (0.0, 5.0))
    np.testing.assert_array_equal(views[0], image)
    direct = project(wall - np.array([5.0, 0.0, 0.0]), spec).range  # the wall seen from 5 m ahead
    both = (views[1] > 0) & (direct > 0)
    assert both.sum() > 200
    assert np.median(np.abs(views[1][both] - direct[both])) < 0.5
    assert np.median(np.abs(image[both] - direct[both])) > 2.0  # the move changed the ranges


def _results_file(path, methods: dict[str, tuple[float, float, float]]):
    import json

    rows = [{"name": n, "recall_at_1": r1, "recall_at_1pct": r1p, "f1_max": f1}
            for n, (r1, r1p, f1) in methods.items()]
    path.write_text(json.dumps({"methods": rows}))
    return path


def test_ablation_seeds_step_verdict_needs_every_seed_to_agree() -> None:
    from scripts.ablation_seeds import step_verdict

    assert step_verdict([0.02, 0.001]) == "helps"
    assert step_verdict([-0.02, -0.001]) == "hurts"
    assert step_verdict([0.05, -0.01]) == "not resolved"
    assert step_verdict([0.0, 0.03]) == "not resolved"  # a tie is neither
    assert step_verdict([]) == "not resolved"


def test_ablation_seeds_reads_each_seed_and_compares_neighbouring_rows(tmp_path, capsys) -> None:
    import json

    from scripts.ablation_seeds import main

    seed0 = _results_file(tmp_path / "s0.json", {"a": (0.6, 0.8, 0.5), "b": (0.5, 0.7, 0.4),
                                                 "c": (0.55, 0.9, 0.45)})
    seed1 = _results_file(tmp_path / "s1.json", {"a1": (0.7, 0.8, 0.6), "b1": (0.6, 0.9, 0.5),
                                                 "c1": (0.5, 0.9, 0.4)})
    out = tmp_path / "table.json"
    main(["--entry", f"A|0|{seed0}|a", "--entry", f"B|0|{seed0}|b", "--entry", f"C|0|{seed0}|c",
          "--entry", f"A|1|{seed1}|a1", "--entry", f"B|1|{seed1}|b1", "--entry", f"C|1|{seed1}|c1",
          "--json", str(out)])
    report = json.loads(out.read_text())
    assert list(report["rows"]) == ["A", "B", "C"]
    assert report["rows"]["B"]["1"]["recall_at_1pct"] == 0.9
    first, second = report["steps"]
    assert (first["from"], first["to"], first["verdict"]) == ("A", "B", "hurts")
    np.testing.assert_allclose(first["deltas"], [-0.1, -0.1])
    assert second["verdict"] == "not resolved"  # +0.05 with seed 0, -0.1 with seed 1
    np.testing.assert_allclose(second["mean_delta"], -0.025)
    assert "A -> B: -0.100, -0.100 (mean -0.100): hurts" in capsys.readouterr().out


def test_ablation_seeds_refuses_a_missing_method_a_repeated_seed_and_a_bad_entry(tmp_path) -> None:
    import argparse

    from scripts.ablation_seeds import collect, parse_entry

    results = _results_file(tmp_path / "r.json", {"a": (0.6, 0.8, 0.5)})
    with pytest.raises(KeyError, match="no method 'b'"):
        collect([parse_entry(f"A|0|{results}|b")])
    with pytest.raises(ValueError, match="given twice"):
        collect([parse_entry(f"A|0|{results}|a"), parse_entry(f"A|0|{results}|a")])
    with pytest.raises(argparse.ArgumentTypeError, match="ROW\\|SEED"):
        parse_entry(f"A|0|{results}")
    with pytest.raises(argparse.ArgumentTypeError, match="integer"):
        parse_entry(f"A|zero|{results}|a")


def test_label_reach_counts_each_unordered_pair_once_in_its_distance_band() -> None:
    from scripts.label_reach import band_counts

    centres = np.array([[0.0, 0, 0], [30.0, 0, 0], [60.0, 0, 0], [200.0, 0, 0]])
    overlap = np.array([[1.0, 0.6, 0.35, 0.0],
                        [0.6, 1.0, 0.2, 0.0],
                        [0.35, 0.2, 1.0, 0.0],
                        [0.0, 0.0, 0.0, 1.0]], dtype=np.float32)
    # below 40 m: (0, 1) and (1, 2), one above 0.3; 40-80 m: (0, 2) only; the diagonal never counts
    near = band_counts(overlap, centres, 0.0, 40.0)
    assert near[:2] == (2, 1) and near[2] == pytest.approx(0.8)
    far = band_counts(overlap, centres, 40.0, 80.0)
    assert far[:2] == (1, 1) and far[2] == pytest.approx(0.35)
    assert band_counts(overlap, centres, 80.0, 130.0) == (0, 0, 0.0)  # frame 3 is 140-200 m away


def _write_log(path, rows) -> None:
    lines = ["step,loss,seconds,val_recall_at_1,val_recall_at_1pct"]
    lines += [f"{s},0.5,{s}.0,{r if r is not None else ''},{'' if r is None else 0.9}" for s, r in rows]
    path.write_text("\n".join(lines) + "\n")


def test_val_curves_reads_only_validated_steps_and_refuses_mismatched_steps(tmp_path, capsys) -> None:
    from scripts.val_curves import main, val_points

    a, b, c = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "c.csv"
    _write_log(a, [(1, None), (2, 0.25), (3, None), (4, 0.5)])
    _write_log(b, [(2, 0.75), (4, 0.625)])
    _write_log(c, [(2, 0.75), (3, 0.625)])
    assert val_points(a) == ([2, 4], [0.25, 0.5])
    png = tmp_path / "v.png"
    main(["--log", f"a={a}", "--log", f"b={b}", "--png", str(png)])
    assert png.stat().st_size > 0
    assert "4: 0.625" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="validated at steps"):
        main(["--log", f"a={a}", "--log", f"c={c}", "--png", str(png)])
    with pytest.raises(SystemExit, match="LABEL=CSV"):
        main(["--log", str(a), "--png", str(png)])


def _ship_town(tmp_path, name: str, descriptor_r1: float, service_r1: float, service_r1pct: float) -> str:
    results = tmp_path / f"{name}_results.json"
    results.write_text(json.dumps({"methods": [{"name": "net", "recall_at_1": descriptor_r1}]}))
    summary = tmp_path / f"{name}_service.json"
    rows = [{"order": "service order", "criterion": "overlap", "recall_at_1": 0.0, "recall_at_1pct": 0.0},
            {"order": "nearest agreeing, 8 m / 20 deg", "criterion": "overlap", "recall_at_1": service_r1,
             "recall_at_1pct": service_r1pct},
            {"order": "nearest agreeing, 8 m / 20 deg", "criterion": "distance", "recall_at_1": 1.0,
             "recall_at_1pct": 1.0}]
    summary.write_text(json.dumps({"rows": rows}))
    return f"net|{results}|{summary}"


def test_ship_decision_reads_the_service_row_and_needs_all_three_conditions(tmp_path) -> None:
    from scripts.ship_decision import decide, mean_scores

    # values exact in binary, so that the means are exact and the ties below are real ties
    towns = [_ship_town(tmp_path, "s1", 0.5, 0.875, 0.9375), _ship_town(tmp_path, "s2", 0.75, 0.9375, 1.0)]
    shipped = mean_scores(towns)
    assert shipped == {"descriptor_r1": 0.625, "service_r1": 0.90625, "service_r1pct": 0.96875}
    better = {"descriptor_r1": 0.63, "service_r1": 0.90625, "service_r1pct": 0.97}
    assert decide(shipped, better)["replace"]  # an equal service R@1 is allowed by (b)
    assert not decide(shipped, {**better, "service_r1pct": 0.96875})["replace"]  # (a) needs a strict gain
    assert not decide(shipped, {**better, "service_r1": 0.906})["replace"]
    assert not decide(shipped, {**better, "descriptor_r1": 0.625})["replace"]


def test_ship_decision_refuses_a_summary_without_the_service_row(tmp_path) -> None:
    from scripts.ship_decision import town_scores

    entry = _ship_town(tmp_path, "s1", 0.5, 0.9, 0.9)
    summary = entry.split("|")[2]
    Path(summary).write_text(json.dumps({"rows": []}))
    with pytest.raises(SystemExit, match="nearest agreeing"):
        town_scores(entry)


def test_miss_distance_bands_by_hand() -> None:
    from scripts.miss_distance_study import band_table

    nearest = np.array([0.5, 3.9, 4.0, 12.0, 65.0, 70.0])
    ranks = np.array([0, 2, -1, 0, 20, -1])  # -1: no true match ranked
    rows = band_table(nearest, ranks, [0.0, 4.0, 30.0], n=3,
                      nearest_frame_m=np.array([0.5, 3.0, 4.0, 11.0, 62.0, 79.0]))
    assert [r["queries"] for r in rows] == [2, 2, 2]
    assert [r["nearest_frame_m"] for r in rows] == [[0.5, 3.0], [4.0, 11.0], [62.0, 79.0]]
    assert rows[0]["recall_at_1"] == 0.5 and rows[0]["recall_at_n"] == 1.0  # ranks 0 and 2 < 3
    assert rows[1]["recall_at_1"] == 0.5 and rows[1]["recall_at_n"] == 0.5  # 4.0 m falls in [4, 30)
    assert rows[2]["to_m"] == np.inf and rows[2]["recall_at_n"] == 0.0  # rank 20 is beyond n, -1 never counts
    empty = band_table(nearest, ranks, [100.0], n=3)
    assert empty[0]["queries"] == 0 and np.isnan(empty[0]["recall_at_1"])
    assert "nearest_frame_m" not in empty[0]
