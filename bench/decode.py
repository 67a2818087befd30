"""Decode of a KITTI ``.bin`` scan to its range image: what the service does with a posted scan before it
encodes it (``model.formats.read_scan``, then ``model.range_image.range_image``).

Usage::

    python -m bench.decode [--scans 4] [--repeats 15] [--points 108000] [--out PATH]

``--scans`` simulated HDL-64E scans (``train`` preset), each cut or cycled to ``--points`` points (108k
points of float32 x, y, z, intensity: the 1.7 MB ``.bin`` of a 2,000-column HDL-64E sweep), are serialised
as ``.bin`` bytes and decoded ``--repeats`` times each, the stages interleaved. Reported per stage: the
median wall ms and the median CPU ms (``time.process_time``, which a loaded machine inflates far less).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, sim_scans, write_result

DEFAULT_SCANS = 4
DEFAULT_REPEATS = 15
DEFAULT_POINTS = 108_000  # x 16 bytes = 1.73 MB


def run(scans: int = DEFAULT_SCANS, repeats: int = DEFAULT_REPEATS, points: int = DEFAULT_POINTS,
        out: Path | None = None) -> dict[str, Any]:
    from model.formats import read_scan
    from model.range_image import PRESETS, range_image

    spec = PRESETS["HDL-64E"]
    blobs = []
    for cloud in sim_scans(scans, preset="train"):
        cloud = np.resize(np.asarray(cloud, dtype="<f4"), (points, 4))  # cut or cycle to the size
        blobs.append(np.ascontiguousarray(cloud).tobytes())
    wall: dict[str, list[float]] = {"parse": [], "projection": [], "total": []}
    cpu: dict[str, list[float]] = {"parse": [], "projection": [], "total": []}
    for _ in range(repeats):
        for blob in blobs:
            w0, c0 = time.perf_counter(), time.process_time()
            scan = read_scan(blob, None, "scan.bin")
            w1, c1 = time.perf_counter(), time.process_time()
            range_image(scan.points, spec)
            w2, c2 = time.perf_counter(), time.process_time()
            for name, (wa, wb, ca, cb) in {"parse": (w0, w1, c0, c1), "projection": (w1, w2, c1, c2),
                                           "total": (w0, w2, c0, c2)}.items():
                wall[name].append((wb - wa) * 1e3)
                cpu[name].append((cb - ca) * 1e3)
    rows = [{"stage": name, "wall_p50_ms": float(np.median(wall[name])),
             "cpu_p50_ms": float(np.median(cpu[name]))} for name in wall]
    doc = {"config": {"scans": scans, "repeats": repeats, "points": points, "bytes": len(blobs[0]),
                      "loadavg_1m_end": os.getloadavg()[0]}, "stages": rows}
    path = write_result("decode", doc, out)
    print(f"{len(blobs[0]) / 1e6:.2f} MB .bin, {points} points, {scans} scans x {repeats}")
    print(format_table(rows))
    print(f"wrote {path}")
    return doc


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scans", type=int, default=DEFAULT_SCANS)
    p.add_argument("--repeats", type=int, default=DEFAULT_REPEATS)
    p.add_argument("--points", type=int, default=DEFAULT_POINTS)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    run(args.scans, args.repeats, args.points, args.out)


if __name__ == "__main__":
    main()
