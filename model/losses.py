"""Training losses: the overlap regression loss of Eq. (9) and the triplet-style baselines.

All functions take descriptor matrices ``dq [Nq, D]`` (queries) and ``dr [Nr, D]`` (references) and, where
needed, the ground-truth overlap matrix ``overlap [Nq, Nr]`` in [0, 1] (Eq. 10, model/overlap.py), so one
batch gives ``Nq x Nr`` supervised pairs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

NORM_EPS: float = 1e-12
POSITIVE_OVERLAP: float = 0.3  # OverlapTransformer: a pair with overlap > 0.3 is a positive
MARGIN_TRIPLET: float = 0.5
MARGIN_QUADRUPLET: float = 0.3
REDUCTIONS = ("sum", "mean")
LISTWISE_TEMPERATURE: float = 0.1  # cosine / temperature are the logits of the listwise term


def similarity(dq: torch.Tensor, dr: torch.Tensor) -> torch.Tensor:
    """Eq. (11): ``Sim = (cos(dq_i, dr_j) + 1) / 2`` for every pair; returns ``[Nq, Nr]`` in [0, 1]."""
    if dq.ndim != 2 or dr.ndim != 2 or dq.shape[1] != dr.shape[1]:
        raise ValueError(f"expected [Nq, D] and [Nr, D], got {tuple(dq.shape)} and {tuple(dr.shape)}")
    cos = F.normalize(dq, dim=1, eps=NORM_EPS) @ F.normalize(dr, dim=1, eps=NORM_EPS).T
    return 0.5 * (cos + 1.0)


def _check_overlap(dq: torch.Tensor, dr: torch.Tensor, overlap: torch.Tensor) -> None:
    if overlap.shape != (dq.shape[0], dr.shape[0]):
        raise ValueError(f"overlap must be [{dq.shape[0]}, {dr.shape[0]}], got {tuple(overlap.shape)}")


def overlap_regression_loss(
    dq: torch.Tensor, dr: torch.Tensor, overlap: torch.Tensor, reduction: str = "sum"
) -> torch.Tensor:
    """Eq. (9): ``sum_i sum_j |Sim(dq_i, dr_j) - Over(i, j)|`` over all query x reference pairs.

    Args:
        reduction: "sum" (the paper's form) or "mean" (same minimiser, batch-size independent scale).
    """
    return _l1(similarity(dq, dr), dq, dr, overlap, reduction)


def overlap_cosine_loss(
    dq: torch.Tensor, dr: torch.Tensor, overlap: torch.Tensor, reduction: str = "mean"
) -> torch.Tensor:
    """Eq. (9) with the overlap regressed by ``max(cos, 0)`` instead of Sim of Eq. (11).

    Eq. (11) maps cos in [-1, 1] to [0, 1], so Eq. (9) asks every non-overlapping pair for cos = -1: more
    than two descriptors can never all be antipodal, and with most batch pairs at overlap 0 those
    unreachable targets dominate the gradient and squeeze the overlapping pairs to cos ~ 2 Over - 1.
    Clipping the cosine at 0 asks non-overlapping scans only to be orthogonal (reachable in 256-d) and
    gives overlapping pairs the whole range cos = Over. The ranking (by cosine) is the same as Eq. (12).
    """
    cos = 2.0 * similarity(dq, dr) - 1.0
    return _l1(cos.clamp(min=0.0), dq, dr, overlap, reduction)


def overlap_listwise_loss(
    dq: torch.Tensor, dr: torch.Tensor, overlap: torch.Tensor,
    temperature: float = LISTWISE_TEMPERATURE, exclude_diagonal: bool = False,
) -> torch.Tensor:
    """Ranking term (beyond the paper): each query's softmax over its references should follow the overlaps.

    For query i, ``p_ij = Over(i, j) / sum_j Over(i, j)`` is the target distribution over the references
    and ``q_ij = softmax_j(cos(dq_i, dr_j) / temperature)`` the predicted one; the loss is the mean over
    queries of the cross-entropy ``-sum_j p_ij log q_ij``. Unlike Eq. (9), which scores every pair on its
    own, this compares each query's references with each other, so a far look-alike that scores above a
    true neighbour is penalised however many easy far pairs are already right. Queries whose references
    all have overlap 0 carry no target and are skipped.

    Args:
        exclude_diagonal: drop j = i (when ``dq`` and ``dr`` are the same images, a scan is not its own
            reference).
    """
    _check_overlap(dq, dr, overlap)
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    cos = 2.0 * similarity(dq, dr) - 1.0
    target = overlap.to(dq.dtype).clamp(min=0.0)
    logits = cos / temperature
    if exclude_diagonal:
        if dq.shape[0] != dr.shape[0]:
            raise ValueError("exclude_diagonal needs as many queries as references")
        eye = torch.eye(dq.shape[0], dtype=torch.bool, device=dq.device)
        target = target.masked_fill(eye, 0.0)
        logits = logits.masked_fill(eye, float("-inf"))
    mass = target.sum(dim=1)
    rows = mass > 0
    if not rows.any():
        return dq.sum() * 0.0
    log_q = torch.log_softmax(logits[rows], dim=1)
    p = target[rows] / mass[rows, None]
    # p is 0 wherever log_q is -inf (the diagonal), so the product is taken only where p > 0.
    return -(torch.where(p > 0, p * log_q, torch.zeros_like(p))).sum(dim=1).mean()


def _l1(pred: torch.Tensor, dq: torch.Tensor, dr: torch.Tensor, overlap: torch.Tensor,
        reduction: str) -> torch.Tensor:
    """``sum`` or ``mean`` of ``|pred - overlap|`` over the query x reference pairs."""
    _check_overlap(dq, dr, overlap)
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    err = (pred - overlap.to(dq.dtype)).abs()
    return err.sum() if reduction == "sum" else err.mean()


def lazy_quadruplet_loss(
    dq: torch.Tensor,
    dr: torch.Tensor,
    overlap: torch.Tensor,
    d_other: torch.Tensor | None = None,
    pos_threshold: float = POSITIVE_OVERLAP,
    margin1: float = MARGIN_TRIPLET,
    margin2: float = MARGIN_QUADRUPLET,
) -> torch.Tensor:
    """Lazy triplet / lazy quadruplet loss (PointNetVLAD, as used by OverlapTransformer), batch-wise.

    For each query, references with ``overlap > pos_threshold`` are positives, the others negatives.
    With squared descriptor distances ``d``, the closest positive ``p*`` and the negatives ``n_k``::

        L_q = max_k [m1 + d(q, p*) - d(q, n_k)]_+                     (lazy triplet)
            + max_k [m2 + d(q, p*) - d(o_q, n_k)]_+    if d_other     (lazy quadruplet)

    where ``o_q`` (``d_other[q]``) is an extra scan known to be a negative of the query and of all its
    references. Queries without a positive or without a negative are skipped; returns the mean over the
    others (0 with a gradient path if there are none).

    Args:
        d_other: optional ``[Nq, D]`` descriptors of the extra negatives (quadruplet term); None = triplet.
    """
    _check_overlap(dq, dr, overlap)
    positive = overlap > pos_threshold
    negative = ~positive
    usable = positive.any(dim=1) & negative.any(dim=1)
    dist = torch.cdist(dq, dr).pow(2)  # [Nq, Nr]
    inf = torch.tensor(float("inf"), dtype=dist.dtype, device=dist.device)
    d_pos = torch.where(positive, dist, inf).amin(dim=1)  # closest positive
    ninf = -inf
    loss = torch.where(negative, (margin1 + d_pos[:, None] - dist).clamp(min=0), ninf).amax(dim=1)
    if d_other is not None:
        if d_other.shape != dq.shape:
            raise ValueError(f"d_other must be {tuple(dq.shape)}, got {tuple(d_other.shape)}")
        dist_other = (d_other[:, None, :] - dr[None, :, :]).pow(2).sum(-1)  # [Nq, Nr]
        second = torch.where(negative, (margin2 + d_pos[:, None] - dist_other).clamp(min=0), ninf).amax(dim=1)
        loss = loss + second
    if not usable.any():
        return dq.sum() * 0.0
    return loss[usable].mean()


def batch_all_triplet_loss(
    dq: torch.Tensor,
    dr: torch.Tensor,
    overlap: torch.Tensor,
    pos_threshold: float = POSITIVE_OVERLAP,
    margin: float = MARGIN_TRIPLET,
) -> torch.Tensor:
    """Triplet loss over every (query, positive, negative) triplet of the batch ("batch all").

    ``L = mean over active triplets of [m + d(q, p) - d(q, n)]_+`` with squared descriptor distances,
    where a triplet is active when its hinge is above zero (Hermans et al., "In defense of the triplet
    loss"). Why it exists: at initialisation this network's descriptors are nearly identical (mean
    pairwise cosine about 0.998 on a val batch), so the lazy (hardest-negative) form starts at the margin
    and stays there or collapses; averaging over all active triplets gives a gradient from every
    informative triplet instead of one per query. Positives and negatives as in ``lazy_quadruplet_loss``.
    Returns 0 with a gradient path when no triplet is active.
    """
    _check_overlap(dq, dr, overlap)
    positive = overlap > pos_threshold
    dist = torch.cdist(dq, dr).pow(2)  # [Nq, Nr]
    hinge = (margin + dist[:, :, None] - dist[:, None, :]).clamp(min=0)  # [Nq, positive, negative]
    valid = positive[:, :, None] & ~positive[:, None, :]
    active = valid & (hinge > 0)
    if not active.any():
        return dq.sum() * 0.0
    return hinge[active].mean()
