"""Verified hits through a real server on loopback: relative pose and accepted per hit, and the query
filter ``accepted_only`` (service/search.py)."""

import numpy as np
import pytest

from service.client import Client
from service.process import ServiceProcess
from tests.service_util import TINY_GEOMETRY, make_checkpoint, pose_at, synthetic_scan

pytestmark = pytest.mark.e2e
PLACES = 6


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("verify")
    model = make_checkpoint(root / "tiny.pt")
    with ServiceProcess(root / "data", model) as svc:
        yield svc


def test_accepted_only_keeps_the_accepted_hits(service):
    with Client(service.url) as c:
        c.create_map("town", geometry=TINY_GEOMETRY)
        ids = [c.add_keyframe("town", pose_at(100.0 * i, 0.0), synthetic_scan(i)).id for i in range(PLACES)]

        # the inserted scan itself: its keyframe comes back verified and accepted, identity pose
        every = c.query("town", synthetic_scan(2), k=PLACES)
        top = every.hits[0]
        assert top.keyframe_id == ids[2] and top.verified and top.accepted
        rel = top.relative_pose
        assert np.allclose(rel["matrix"], np.eye(4), atol=0.05)
        assert rel["verified_overlap"] == pytest.approx(top.overlap_estimate)
        info = np.array(rel["information"])
        assert info.shape == (6, 6) and np.allclose(info, info.T)
        assert all(h.verified for h in every.hits[:5]) and not every.hits[5].verified
        assert all(h.overlap_estimate is None and h.relative_pose is None for h in every.hits[5:])
        assert [h.keyframe_id for h in every.hits if h.accepted] == [ids[2]]

        only = c.query("town", synthetic_scan(2), k=PLACES, filters={"accepted_only": True})
        assert [h.keyframe_id for h in only.hits] == [ids[2]] and only.hits[0].accepted

        # a place the map does not hold: hits come back, none accepted, and accepted_only gives none
        elsewhere = c.query("town", synthetic_scan(999), k=PLACES)
        assert elsewhere.hits and not any(h.accepted for h in elsewhere.hits)
        assert c.query("town", synthetic_scan(999), k=PLACES, filters={"accepted_only": True}).hits == []
