"""Contract fuzzing: schemathesis generates requests from the committed openapi/openapi.json and sends them to
a real server (auth on, admin key). No answer may be a 5xx, an undocumented status, a body that breaks its
declared schema, or a 2xx to data the schema calls invalid.

Budget: ``CCTNET_FUZZ_EXAMPLES`` examples per operation and mode (positive and negative); the default makes
just over 1,000 cases (some operations have fewer distinct inputs) in about a minute on two busy cores.
Generation is derandomised so CI runs repeat; set ``CCTNET_FUZZ_RANDOM=1`` to explore new inputs.
Failures are collected, one example per kind, and reported
together with a curl line that reproduces each.
"""

from __future__ import annotations

import os
import zlib
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest

schemathesis = pytest.importorskip("schemathesis")

from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.generation import GenerationMode  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)

from model.formats import write_npy, write_pcd, write_ply  # noqa: E402
from model.pointcloud2 import make_cloud  # noqa: E402
from model.ros2_cdr import serialize_pointcloud2  # noqa: E402
from tests.reliability_util import KEY_HEADER, ROLES, create_map, keyed_service, keyframe_form, rss_kib  # noqa: E402
from tests.service_util import synthetic_scan, tar_gz  # noqa: E402

pytestmark = pytest.mark.e2e

SPEC = Path(__file__).resolve().parent.parent / "openapi" / "openapi.json"
DEFAULT_EXAMPLES = 36
EXAMPLES = int(os.environ.get("CCTNET_FUZZ_EXAMPLES", str(DEFAULT_EXAMPLES)))
MIN_CASES = 1000
RANDOM = os.environ.get("CCTNET_FUZZ_RANDOM") == "1"
MAP = "town"
SEED_KEYFRAMES = 4
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance,
          negative_data_rejection]
# Fewer generated cases than this for one operation and mode means the generator is stuck, not the API.
MIN_PER_OPERATION = 1
REQUEST_TIMEOUT_S = 30.0
KEY_ID_SHIFT = 1000
# Real snapshot archives of the seeded map, filled by the fixture, sampled by the gzip strategy.
ARCHIVES: list[bytes] = []


# ------------------------------------------------------------------------------------------------- bodies
def _points(seed: int) -> np.ndarray:
    return synthetic_scan(seed, n=400)


seeds = st.integers(0, 40)
garbage = st.binary(max_size=600)
scan_bytes = st.one_of(
    garbage,
    seeds.map(lambda s: np.ascontiguousarray(_points(s), dtype="<f4").tobytes()),
    seeds.map(lambda s: write_npy(_points(s))),
    seeds.map(lambda s: write_pcd(_points(s), binary=bool(s % 2))),
    seeds.map(lambda s: write_ply(_points(s), binary=bool(s % 2))),
    st.tuples(seeds, st.integers(1, 200)).map(lambda t: write_npy(_points(t[0]))[:-t[1]]),  # truncated
    seeds.map(lambda s: serialize_pointcloud2(make_cloud(_points(s), height=(1, 2, 4, 8)[s % 4]),
                                              little_endian=s % 3 > 0)),
    st.tuples(seeds, st.integers(1, 200)).map(
        lambda t: serialize_pointcloud2(make_cloud(_points(t[0])))[:-t[1]]),  # truncated
)
archives = st.one_of(
    garbage,
    garbage.map(zlib.compress),
    st.dictionaries(st.sampled_from(["manifest.json", "keyframes.jsonl", "../x", "/etc/x", "a/b"]),
                    garbage, max_size=3).map(tar_gz),
    st.integers(0, 10**6).map(lambda i: ARCHIVES[i % len(ARCHIVES)]),
    st.tuples(st.integers(0, 10**6), st.integers(1, 400)).map(
        lambda t: ARCHIVES[t[0] % len(ARCHIVES)][:-t[1]]),
)
for media in ("application/octet-stream", "application/x-npy", "application/x-pcd", "application/x-ply",
              "application/x-ros2-pointcloud2"):
    schemathesis.openapi.media_type(media, scan_bytes)
schemathesis.openapi.media_type("application/gzip", archives)


# ------------------------------------------------------------------------------------------------- server
@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # quotas off: the fuzzer sends its cases as fast as the server answers (quotas: test_service_hardening)
    svc, keys = keyed_service(tmp_path_factory.mktemp("fuzz"), extra_env={"CCTNET_QUOTA_PER_S": "0"})
    with svc:
        with httpx.Client(base_url=svc.url, timeout=REQUEST_TIMEOUT_S) as c:
            create_map(c, MAP, keys["admin"])
            ids = []
            for i in range(SEED_KEYFRAMES):
                files, data = keyframe_form(i, session_id="s1")
                r = c.post(f"/v1/maps/{MAP}/keyframes", files=files, data=data,
                           headers={KEY_HEADER: keys["write"]})
                assert r.status_code == 201, r.text
                ids.append(r.json()["id"])
            r = c.get(f"/v1/maps/{MAP}/snapshot", headers={KEY_HEADER: keys["read"]})
            assert r.status_code == 200
            ARCHIVES.append(r.content)
        yield svc, keys, ids


def _aim(case, ids: list[int], aim: int) -> None:
    """Point most cases at the seeded map and keyframes, so they reach past the 404s; keep the fuzzer's
    deletes off the seeded map, its keyframes and the test's own API keys (ids 1-3)."""
    params = case.path_parameters
    if params is None:
        return
    if "key_id" in params and isinstance(params["key_id"], int) and params["key_id"] <= len(ROLES):
        params["key_id"] += KEY_ID_SHIFT
    if aim == 0 or case.method.upper() == "DELETE":
        return
    if "map_name" in params:
        params["map_name"] = MAP
    if "keyframe_id" in params:
        params["keyframe_id"] = ids[aim % len(ids)]


class Tally:
    """What the fuzzing saw: cases per (operation, mode), statuses, and one example per kind of failure."""

    def __init__(self) -> None:
        self.tried: Counter[tuple[str, str]] = Counter()
        self.statuses: Counter[int] = Counter()
        self.failures: dict[tuple[str, ...], str] = {}


def _fuzz(operation, mode, base_url: str, session, ids: list[int], tally: Tally) -> None:  # noqa: ANN001
    label = (operation.label, mode.value)

    @given(case=operation.as_strategy(generation_mode=mode), aim=st.integers(0, 3))
    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=not RANDOM,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    def run(case, aim):
        _aim(case, ids, aim)
        tally.tried[label] += 1
        response = case.call(base_url=base_url, session=session, timeout=REQUEST_TIMEOUT_S)
        tally.statuses[response.status_code] += 1
        try:
            case.validate_response(response, checks=CHECKS)
        except (AssertionError, BaseExceptionGroup) as exc:  # FailureGroup: one entry per broken check
            kind = (*label, f"{response.status_code} {type(exc).__name__}")
            tally.failures.setdefault(kind, str(exc)[:2000])

    try:
        run()
    except Unsatisfiable:  # no negative request exists for an operation without parameters or body
        if mode is GenerationMode.POSITIVE:
            raise


def test_no_5xx_and_no_contract_violations(server):
    import requests

    svc, keys, ids = server
    schema = schemathesis.openapi.from_path(SPEC)
    # The key travels in the session's header; generating the security header too would override it with
    # random strings (401 for every case). Auth itself is tests/test_auth_routes.py's job.
    schema.config.generation.update(with_security_parameters=False)
    tally = Tally()
    rss_before = rss_kib(svc.pid)
    session = requests.Session()
    session.headers[KEY_HEADER] = keys["admin"]
    for result in schema.get_all_operations():
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            _fuzz(result.ok(), mode, svc.url, session, ids, tally)
    total = sum(tally.tried.values())
    server_errors = sum(n for s, n in tally.statuses.items() if s >= 500)
    report = "\n\n".join(f"{k}:\n{v}" for k, v in tally.failures.items())
    assert not tally.failures, (f"{len(tally.failures)} kinds of contract failure in {total} cases "
                                f"(statuses {dict(tally.statuses)}):\n{report}")
    assert server_errors == 0
    if EXAMPLES >= DEFAULT_EXAMPLES:  # the CI budget must reach the promised number of cases
        assert total >= MIN_CASES, (total, dict(tally.tried))
    assert all(n >= MIN_PER_OPERATION for (_, m), n in tally.tried.items() if m == "positive")
    assert httpx.get(f"{svc.url}/healthz").status_code == 200
    print(f"\ncontract fuzz: {total} cases, statuses {dict(sorted(tally.statuses.items()))}, "
          f"RSS {rss_before} -> {rss_kib(svc.pid)} KiB")
