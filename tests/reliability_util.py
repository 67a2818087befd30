"""Helpers for the reliability tests: a real server with API keys, its resident memory, tiny payloads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from service.auth import generate_key, hash_key
from service.process import ServiceProcess
from service.store.sqlite import SqliteMapStore
from tests.service_util import TINY_GEOMETRY, make_checkpoint, pose_at, synthetic_scan

KEY_HEADER = "X-API-Key"
ROLES = ("read", "write", "admin")


def seed_keys(data_dir: Path) -> dict[str, str]:
    """One API key per role, written to the store before the server starts."""
    store = SqliteMapStore(Path(data_dir) / "cctnet.sqlite3")
    keys = {}
    for role in ROLES:
        keys[role] = generate_key()
        store.add_api_key(f"{role}-key", role, hash_key(keys[role]))
    store.close()
    return keys


def keyed_service(root: Path,
                  extra_env: dict[str, str] | None = None) -> tuple[ServiceProcess, dict[str, str]]:
    """A (not yet started) uvicorn process with auth on, a tiny model, and keys for every role."""
    root = Path(root)
    model = make_checkpoint(root / "tiny.pt")
    keys = seed_keys(root / "data")
    return ServiceProcess(root / "data", model, auth=True, extra_env=extra_env), keys


def rss_kib(pid: int) -> int:
    """Resident set size of a process (VmRSS in /proc/<pid>/status), KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def kitti_bytes(seed: int, n: int = 3000) -> bytes:
    return np.ascontiguousarray(synthetic_scan(seed, n), dtype="<f4").tobytes()


def keyframe_form(seed: int, **meta: object) -> tuple[dict, dict]:
    """(files, data) of a multipart keyframe insert for the tiny model's sensor."""
    meta = {"pose": pose_at(float(seed), 0.0), "timestamp": float(seed), **meta}
    return {"scan": ("scan.bin", kitti_bytes(seed))}, {"meta": json.dumps(meta)}


def create_map(client, name: str, key: str, **fields: object) -> None:  # noqa: ANN001 - httpx client
    r = client.post("/v1/maps", json={"name": name, "geometry": TINY_GEOMETRY, **fields},
                    headers={KEY_HEADER: key})
    if r.status_code != 201:
        raise RuntimeError(f"create map {name}: {r.status_code} {r.text}")
