"""What one ``GET /v1/maps/{map}/closures?format=g2o`` answer costs at the cap, against the JSON pages of the
same closures measured in the same run (the baseline).

Builds a throw-away SQLite store with ``--closures`` closures between ``2 * --closures`` keyframes (256-d
descriptors, as the shipped model's), then times the route's work off the event loop (read every closure,
their keyframes' poses, the g2o text: service/closures.py, service/pose_graph.py) and the JSON listing of the
same closures (``list_closures`` pages of ``max_page`` turned into ``ClosurePublic``), and the Python heap
peak of the g2o export (tracemalloc, a separate pass: it slows what it watches). The cap
``CCTNET_MAX_POSE_GRAPH_CLOSURES`` (service/config.py) is chosen from these figures (docs/api.md).

Usage::

    python -m bench.pose_graph_export [--closures 20000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from bench.common import BYTES_PER_MIB, machine_info

DESCRIPTOR_DIM = 256  # the shipped model's


def main() -> None:
    from service import closures
    from service.config import Settings
    from service.pose_graph import g2o_text
    from service.store.base import NewClosure, NewKeyframe
    from service.store.sqlite import SqliteMapStore

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--closures", type=int, default=Settings().max_pose_graph_closures)
    n = parser.parse_args().closures
    page = Settings().max_page
    descriptor = np.ones(DESCRIPTOR_DIM, np.float32) / np.sqrt(DESCRIPTOR_DIM)
    frames = [NewKeyframe(pose=np.eye(4), timestamp=float(i), robot_id="robot-1", session_id="run", tags=[],
                          metadata={"frame": i}, descriptor=descriptor, column_features=b"", range_image=None,
                          model_checksum="0" * 64) for i in range(2 * n)]
    edges = [NewClosure(keyframe_id=2 * i + 1, matched_id=2 * i, relative_pose=np.eye(4),
                        information=np.eye(6) * 50.0, yaw_deg=0.0, verified_overlap=0.8, fitness_rmse_m=0.1,
                        similarity=0.9) for i in range(n)]
    with tempfile.TemporaryDirectory() as tmp:
        store = SqliteMapStore(Path(tmp) / "bench.sqlite3")
        record = store.create_map("bench", {}, "flat", "", True, "0" * 64, keyframes=frames, closures=edges)

        def export() -> str:
            found = closures.all_closures(store, record.id, page, n + 1)
            vertices, graph = closures.pose_graph_of(store, record.id, found)
            return g2o_text(vertices, [c.edge() for c in graph])

        def json_pages() -> int:
            found = closures.all_closures(store, record.id, page)
            return len([closures.closure_public(record, c).model_dump_json() for c in found])

        t0 = time.perf_counter()
        text = export()
        g2o_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        json_pages()
        json_s = time.perf_counter() - t0
        tracemalloc.start()
        export()
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        store.close()
    print(f"machine: {machine_info()}")
    print(f"{n} closures: g2o export {g2o_s:.2f} s ({len(text) / BYTES_PER_MIB:.1f} MiB of text), JSON pages "
          f"of the same closures {json_s:.2f} s, ratio {g2o_s / json_s:.2f}; heap peak of the export "
          f"{peak / BYTES_PER_MIB:.0f} MiB ({peak / n / 1024:.1f} KiB a closure)")


if __name__ == "__main__":
    main()
