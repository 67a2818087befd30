"""Loop closures: what localize (add=true) records from its accepted hits, and their public shape.

Every accepted hit of a localize call that added its scan is one closure: an edge from the hit's keyframe
to the new keyframe with the verified relative pose and its information matrix, ready for a pose-graph
back-end. The keyframe is written first, then its closures (two transactions): a crash between them
leaves the keyframe without its closures, and the call was never answered.
"""

from __future__ import annotations

import numpy as np
from starlette.concurrency import run_in_threadpool

from service.schemas import ClosurePublic, Hit, RelativePose
from service.state import ServiceState
from service.store.base import ClosureRecord, MapRecord, NewClosure


def closures_of(keyframe_id: int, hits: list[Hit]) -> list[NewClosure]:
    """One closure per accepted hit (accepted hits are verified, so they carry a relative pose)."""
    return [NewClosure(keyframe_id=keyframe_id, matched_id=h.keyframe_id,
                       relative_pose=np.asarray(h.relative_pose.matrix, dtype=np.float64),
                       information=np.asarray(h.relative_pose.information, dtype=np.float64),
                       yaw_deg=h.relative_pose.yaw_deg, verified_overlap=h.relative_pose.verified_overlap,
                       fitness_rmse_m=h.relative_pose.fitness_rmse_m, similarity=h.similarity)
            for h in hits if h.accepted and h.relative_pose is not None]


async def record_closures(state: ServiceState, record: MapRecord, keyframe_id: int,
                          hits: list[Hit]) -> list[ClosureRecord]:
    """Store the closures of ``keyframe_id``'s accepted hits (durable when this returns)."""
    new = closures_of(keyframe_id, hits)
    if not new:
        return []
    return await run_in_threadpool(state.store.add_closures, record.id, new)


def closure_public(record: MapRecord, c: ClosureRecord) -> ClosurePublic:
    from scipy.spatial.transform import Rotation

    pose = c.relative_pose
    quaternion = Rotation.from_matrix(pose[:3, :3]).as_quat()
    # converged: a hit is accepted only where its registration converged (model/recognition/verification.py)
    relative = RelativePose(matrix=pose.tolist(), position=pose[:3, 3].tolist(),
                            quaternion=[float(v) for v in quaternion], yaw_deg=c.yaw_deg,
                            information=c.information.tolist(), fitness_rmse_m=c.fitness_rmse_m,
                            verified_overlap=c.verified_overlap, converged=True)
    return ClosurePublic(id=c.id, map=record.name, keyframe_id=c.keyframe_id,
                         matched_keyframe_id=c.matched_id, similarity=c.similarity, relative_pose=relative,
                         created_at=c.created_at)
