"""What ``cctnet eval`` ranks is what the live service answers: same scans, same keyframes, same order.

A tiny simulated loop (the ``tiny`` preset: two passes over one block) and a tiny random-weight model. The
evaluation code path (``model.evaluation``: ``build_scorers`` -> ``RecognizerScorer.rank`` and
``evaluate_scorer``) ranks every query against the frames more than ``EXCLUSION`` frames before it. A real
uvicorn process (default settings: the ``default`` profile; the torch encoder, as the eval's) is driven as a
robot would: each frame is queried (the session's last ``EXCLUSION`` keyframes excluded, so the map holds
exactly the eval's database) and then added. Scans travel as their cached range images (``.npy``), so both
sides see the same query image; the store keeps database images at 1 cm, as the eval's in-memory source does.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from model.range_image import LidarSpec
from service.client import Client
from service.process import ServiceProcess

pytestmark = pytest.mark.e2e
SPEC = LidarSpec("small", beams=16, width=120, fov_up_deg=3.0, fov_down_deg=25.0, max_range=80.0)
EXCLUSION = 10
K = 10


def _npy(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(image, dtype=np.float32))
    return buffer.getvalue()


def test_eval_ranking_is_the_live_services_hits_for_the_default_profile(tmp_path: Path) -> None:
    import torch

    from model.cctnet import CCTNetConfig, build_model
    from model.checkpoint import save_checkpoint
    from model.evaluation import EvalConfig, build_scorers, evaluate_scorer, ground_truth
    from model.evaluation.scorers import RecognizerScorer
    from model.scan_cache import cache_sequence, find_sequences
    from sim.generate import generate_preset

    generate_preset("tiny", 0, tmp_path / "data", show_progress=False)
    seq = cache_sequence(find_sequences(tmp_path / "data")[0], SPEC, tmp_path / "cache", progress=False)
    torch.manual_seed(0)
    net = build_model(CCTNetConfig(height=16, width=120, ccm_channels=(4, 4, 8, 8, 8, 8, 8, 8, 8), d_model=16,
                                   heads=2, ffn_dim=32, netvlad_clusters=8, descriptor_dim=16))
    with torch.no_grad():
        net.rtm.proj.bias.zero_()  # distinguishable descriptors from random weights (tests/service_util.py)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, net, SPEC, {"name": "tiny"})

    config = EvalConfig(exclusion=EXCLUSION, criterion="distance", top_n=K)
    base, scorer = build_scorers(seq, config, [("Tiny", ckpt)], [], progress=False, profiles=("default",))
    assert isinstance(scorer, RecognizerScorer) and scorer.config.model_dump() == \
        type(scorer.config)().model_dump()  # the default profile is the config's defaults
    n = len(seq)
    assert n > 3 * EXCLUSION
    evaluated = {}
    for i in range(EXCLUSION + 1, n):
        database = np.arange(i - EXCLUSION)
        top, _ = scorer.rank(i, database, min(K, len(database)))
        evaluated[i] = database[top].tolist()

    served: dict[int, list[int]] = {}
    rankings = set()
    env = {"CCTNET_ENCODER_BACKEND": "torch", "CCTNET_BATCH_MAX_WAIT_MS": "0"}
    with ServiceProcess(tmp_path / "store", ckpt, extra_env=env) as svc, Client(svc.url) as c:
        c.create_map("loop", geometry=SPEC.to_dict())
        frame_of: dict[int, int] = {}
        for i in range(n):
            image = _npy(np.asarray(seq.ranges[i], dtype=np.float32))
            if i > EXCLUSION:
                res = c.query("loop", scan_bytes=image, filename="scan.npy", k=K, session_id="run",
                              filters={"exclude_session_last_n": EXCLUSION})
                served[i] = [frame_of[h.keyframe_id] for h in res.hits]
                rankings.add(res.ranking)
            kf = c.add_keyframe("loop", {"matrix": seq.poses[i].tolist()}, scan_bytes=image,
                                filename="scan.npy", timestamp=float(i), session_id="run")
            frame_of[kf.id] = i
    assert rankings == {"range_alignment"} and len(served) == n - EXCLUSION - 1
    assert all(len(hits) == min(K, i - EXCLUSION) for i, hits in served.items())
    assert served == evaluated
    # and the protocol's top-1 rows are those same first hits
    gt = ground_truth(seq, config, None, progress=False)
    rows = evaluate_scorer(scorer, seq, gt, config, with_yaw=False).top1
    assert {r["query"]: r["match"] for r in rows} == {i: hits[0] for i, hits in served.items()}
    # the descriptor's order differs from it somewhere, so the test sees the recogniser's own order
    plain = {i: int(np.argmax(base.scores(i, np.arange(i - EXCLUSION)))) for i in served}
    assert any(plain[i] != served[i][0] for i in served)
