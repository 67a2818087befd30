"""Does the service find a real KITTI scan again, turned and moved, among a simulated town's keyframes?

    python -m scripts.real_scan_check --scan ../shared/data/kitti-real/000015.bin --split datasets/val_city

One real scan is no benchmark (there is no revisit of it), so this is a smoke test of real geometry through
the service's own path (in-process app, the bundled model, the default settings, real SQLite and FAISS): a
map holds ``--keyframes`` simulated scans of ``--split`` and the real scan, and each query is the real scan
turned by ``theta`` about z and shifted by ``s`` (``q = Rz(theta) p + s``), with ``--dropout`` of its points
removed and Gaussian noise of ``--noise-m`` on the rest. The points are moved, not ray-cast again, so the
query has no new occlusions: easier than a true revisit. By the hits' convention the right answer is the
real keyframe, ``yaw_deg = theta`` and ``bev_offset_m = -Rz(theta)^T s``. Prints, per query, the real
keyframe's rank, its similarity against the best simulated hit's (a real scan among simulated ones is also
told apart by the domain gap, which this shows), and the errors of yaw and offset.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

QUERIES = ((0.0, (0.0, 0.0)), (37.0, (0.0, 0.0)), (90.0, (2.0, -1.0)), (180.0, (5.0, 3.0)),
           (251.0, (-4.0, 6.0)), (13.0, (10.0, 0.0)))


def turned(points: np.ndarray, theta_deg: float, shift_xy: tuple[float, float]) -> np.ndarray:
    """``Rz(theta) p + s`` for points ``[N, >=3]`` (extra columns kept)."""
    c, s = np.cos(np.radians(theta_deg)), np.sin(np.radians(theta_deg))
    out = np.array(points, dtype=np.float32, copy=True)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0], out[:, 1] = c * x - s * y + shift_xy[0], s * x + c * y + shift_xy[1]
    return out


def expected_offset(theta_deg: float, shift_xy: tuple[float, float]) -> np.ndarray:
    """Where the query's sensor stands in the keyframe's frame: ``-Rz(theta)^T s``."""
    c, s = np.cos(np.radians(theta_deg)), np.sin(np.radians(theta_deg))
    return -np.array([c * shift_xy[0] + s * shift_xy[1], -s * shift_xy[0] + c * shift_xy[1]])


def main() -> None:
    from fastapi.testclient import TestClient

    from model.formats import read_kitti_bin
    from model.metrics import wrap_degrees
    from model.scan_cache import find_sequences
    from service.app import create_app
    from service.config import Settings

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", type=Path, required=True, help="a real scan in KITTI .bin layout")
    ap.add_argument("--split", required=True, help="a simulated split whose scans fill the map")
    ap.add_argument("--keyframes", type=int, default=300)
    ap.add_argument("--dropout", type=float, default=0.2)
    ap.add_argument("--noise-m", type=float, default=0.02)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    real = read_kitti_bin(args.scan)
    scans = sorted((find_sequences(args.split)[0] / "velodyne").glob("*.bin"))
    chosen = scans[:: max(1, len(scans) // args.keyframes)][: args.keyframes]
    rows = []
    with tempfile.TemporaryDirectory() as tmp, TestClient(create_app(Settings(
            data_dir=Path(tmp), auth_enabled=False))) as client:
        assert client.post("/v1/maps", json={"name": "m", "sensor": "HDL-64E"}).status_code == 201

        def add(points: np.ndarray, x: float, timestamp: float) -> int:
            meta = {"pose": {"position": [x, 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]},
                    "timestamp": timestamp}
            r = client.post("/v1/maps/m/keyframes", data={"meta": json.dumps(meta)},
                            files={"scan": ("s.bin", np.ascontiguousarray(points, "<f4").tobytes())})
            r.raise_for_status()
            return int(r.json()["id"])

        for i, path in enumerate(chosen):
            add(read_kitti_bin(path), 100.0 * i, float(i))  # 100 m apart: distinct places on the map
        real_id = add(real, -1000.0, -1.0)
        for theta, shift in QUERIES:
            keep = rng.random(len(real)) >= args.dropout
            query = turned(real[keep], theta, shift)
            query[:, :3] += rng.normal(0.0, args.noise_m, (len(query), 3)).astype(np.float32)
            r = client.post("/v1/maps/m/query", data={"meta": json.dumps({"k": 5})},
                            files={"scan": ("q.bin", np.ascontiguousarray(query, "<f4").tobytes())})
            r.raise_for_status()
            hits = r.json()["hits"]
            ids = [h["keyframe_id"] for h in hits]
            rank = ids.index(real_id) + 1 if real_id in ids else None
            others = [h["similarity"] for h in hits if h["keyframe_id"] != real_id]
            row = {"theta_deg": theta, "shift_m": list(shift), "rank": rank, "ranking": r.json()["ranking"],
                   "best_other_similarity": max(others, default=None)}
            if rank is not None:
                hit = hits[rank - 1]
                row["similarity"] = hit["similarity"]
                row["yaw_error_deg"] = float(abs(wrap_degrees(np.array([hit["yaw_deg"] - theta]))[0]))
                if hit["bev_offset_m"] is not None:
                    row["offset_error_m"] = float(np.linalg.norm(np.array(hit["bev_offset_m"])
                                                                 - expected_offset(theta, shift)))
            rows.append(row)
            print(f"theta {theta:6.1f} deg, shift {shift}: rank {rank}, "
                  f"similarity {row.get('similarity', float('nan')):.3f} "
                  f"(best simulated hit {row['best_other_similarity'] or float('nan'):.3f}), "
                  f"yaw error {row.get('yaw_error_deg', float('nan')):.2f} deg, "
                  f"offset error {row.get('offset_error_m', float('nan')):.2f} m", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"scan": str(args.scan), "split": args.split,
                                        "keyframes": len(chosen), "dropout": args.dropout,
                                        "noise_m": args.noise_m, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
