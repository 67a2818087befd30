"""Range images of every frame of a sequence, projected once and cached on disk (float16 .npy).

Training and evaluation read these arrays (memory-mapped) instead of point clouds, so a training step never
touches projection or ray casting. float16 keeps 11 significant bits: at 80 m the step is 0.06 m, far
below the 1 m tolerance of Over().
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.files import writer_tmp
from model.range_image import LidarSpec, project

CACHE_FORMAT_VERSION: int = 1
RANGES_FILE = "ranges.npy"
POSES_FILE = "poses.npy"
INFO_FILE = "info.json"


@dataclass
class CachedSequence:
    """One sequence as arrays: ``ranges`` (N, h, w) float16 metres (-1 empty), ``poses`` (N, 4, 4)."""

    name: str
    ranges: np.ndarray
    poses: np.ndarray
    spec: LidarSpec
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ranges)


def _sequence_files(seq_dir: Path) -> list[Path]:
    return sorted((seq_dir / "velodyne").glob("*.bin"))


def _fingerprint(seq_dir: Path, spec: LidarSpec, sensor: LidarSpec | None = None) -> str:
    files = _sequence_files(seq_dir)
    digest = hashlib.sha256()
    key: dict[str, Any] = {"spec": spec.to_dict(), "v": CACHE_FORMAT_VERSION}
    if sensor is not None:
        key["sensor"] = sensor.to_dict()
    digest.update(json.dumps(key, sort_keys=True).encode())
    digest.update(str(seq_dir.resolve()).encode())
    digest.update(str(len(files)).encode())
    for extra in [seq_dir / "poses.txt", *files[:1], *files[-1:]]:
        if extra.exists():
            stat = extra.stat()
            digest.update(f"{extra.name}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    return digest.hexdigest()[:16]


def is_complete(seq_dir: str | Path) -> bool:
    """True when a sequence is fully written: poses.txt exists and is not older than any scan.

    The simulator writes poses.txt (and its sidecar) after the last scan, so a sequence being (re)generated
    fails this check and must not be cached.
    """
    seq_dir = Path(seq_dir)
    poses = seq_dir / "poses.txt"
    files = _sequence_files(seq_dir)
    if not poses.exists() or not files:
        return False
    newest_scan = max(f.stat().st_mtime_ns for f in files)
    return poses.stat().st_mtime_ns >= newest_scan


def wait_until_complete(seq_dir: str | Path, timeout_s: float, poll_s: float = 15.0) -> None:
    """Block until :func:`is_complete` (a split being regenerated next to a long run); TimeoutError after."""
    import time

    deadline = time.monotonic() + timeout_s
    while not is_complete(seq_dir):
        if time.monotonic() > deadline:
            raise TimeoutError(f"sequence {seq_dir} is incomplete (being written?) after {timeout_s:.0f} s")
        time.sleep(poll_s)


def load_sim_meta(seq_dir: Path) -> dict[str, Any]:
    """The simulator's sidecar ``sim_meta.json`` of a sequence, or {} for real data."""
    path = Path(seq_dir) / "sim_meta.json"
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def cache_sequence(seq_dir: str | Path, spec: LidarSpec, cache_root: str | Path,
                   progress: bool = True, sensor: LidarSpec | None = None) -> CachedSequence:
    """Project every frame of a KITTI-layout sequence once; later calls load the cached arrays.

    Args:
        seq_dir: ``.../sequences/NN`` with ``velodyne/``, ``poses.txt``, ``calib.txt``.
        spec: range-image geometry of the cached images.
        cache_root: directory for the cache (one sub-directory per sequence, spec and sensor).
        sensor: the geometry the scans were taken with, when it makes another image size than ``spec``:
            each scan is projected with it and resampled onto ``spec`` (``model.canonical``), as the
            service feeds a map of that sensor to the model (``service.maps.model_image``).
    """
    from tqdm import tqdm

    from model.canonical import canonical_range_image
    from model.datasets import KittiSequence

    seq_dir = Path(seq_dir)
    if not is_complete(seq_dir):
        raise RuntimeError(f"sequence {seq_dir} is incomplete (poses.txt missing or older than its scans)")
    if sensor is not None and sensor.shape == spec.shape:
        raise ValueError(f"sensor {sensor.name} makes the cached image size {spec.shape}: project with it "
                         "directly (pass it as spec)")
    key = _fingerprint(seq_dir, spec, sensor)
    target = Path(cache_root) / f"{seq_dir.parent.parent.name}_{seq_dir.name}_{key}"
    info_path = target / INFO_FILE
    if info_path.exists():
        info = json.loads(info_path.read_text())
        return CachedSequence(info["name"], np.load(target / RANGES_FILE, mmap_mode="r"),
                              np.load(target / POSES_FILE), LidarSpec.from_dict(info["spec"]),
                              load_sim_meta(seq_dir))
    sequence = KittiSequence(seq_dir)
    n = len(sequence)
    target.mkdir(parents=True, exist_ok=True)
    # Per-writer temporary files renamed into place (model.files.writer_tmp); the info file goes last
    # because its presence marks the cache complete.
    ranges_tmp = writer_tmp(target / RANGES_FILE)
    ranges = np.lib.format.open_memmap(ranges_tmp, mode="w+", dtype=np.float16, shape=(n, *spec.shape))
    for i in tqdm(range(n), desc=f"project {seq_dir.name}", unit="scan", disable=not progress):
        if sensor is None:
            ranges[i] = project(sequence[i].points, spec).range
        else:
            ranges[i] = canonical_range_image(sequence[i].points, sensor, spec)
    ranges.flush()
    del ranges
    ranges_tmp.replace(target / RANGES_FILE)
    poses = np.asarray(sequence.poses, dtype=np.float64)
    poses_tmp = writer_tmp(target / POSES_FILE)
    with poses_tmp.open("wb") as f:
        np.save(f, poses)
    poses_tmp.replace(target / POSES_FILE)
    name = f"{seq_dir.parent.parent.name}/{seq_dir.name}"
    info_tmp = writer_tmp(info_path)
    info_tmp.write_text(json.dumps({"name": name, "spec": spec.to_dict(), "frames": n,
                                    "source": str(seq_dir.resolve()),
                                    "sensor": None if sensor is None else sensor.to_dict()}, indent=2))
    info_tmp.replace(info_path)
    return CachedSequence(name, np.load(target / RANGES_FILE, mmap_mode="r"), poses, spec,
                          load_sim_meta(seq_dir))


def find_sequences(root: str | Path) -> list[Path]:
    """Sequence directories under ``root`` (``root/sequences/NN`` or ``root`` itself being one)."""
    root = Path(root)
    if (root / "velodyne").is_dir():
        return [root]
    found = sorted(p for p in (root / "sequences").glob("*") if (p / "velodyne").is_dir())
    if not found:
        raise FileNotFoundError(f"no KITTI-layout sequence under {root} (expected sequences/NN/velodyne)")
    return found
