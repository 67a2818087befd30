import math

import pytest
import torch

from model.losses import lazy_quadruplet_loss, overlap_regression_loss, similarity

DQ = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
DR = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [3.0, 3.0]])
HALF_PLUS = (1 + 1 / math.sqrt(2)) / 2  # Sim at 45 degrees


def test_similarity_known_values():
    # cos = [[1, -1, 1/sqrt2], [0, 0, 1/sqrt2]] -> (cos + 1) / 2; scale of a descriptor does not matter
    expected = torch.tensor([[1.0, 0.0, HALF_PLUS], [0.5, 0.5, HALF_PLUS]])
    torch.testing.assert_close(similarity(DQ, DR), expected)
    torch.testing.assert_close(similarity(3 * DQ, DR), expected)


def test_similarity_shape_errors():
    with pytest.raises(ValueError):
        similarity(DQ, torch.zeros(3, 5))
    with pytest.raises(ValueError):
        similarity(DQ[0], DR)


def test_overlap_regression_loss_known_value():
    overlap = torch.tensor([[0.8, 0.1, 0.5], [0.5, 0.0, 1.0]])
    # |1-.8| + |0-.1| + |.85355-.5| + |.5-.5| + |.5-0| + |.85355-1| = 0.2 + 0.1 + 0.35355 + 0 + 0.5 + 0.14645
    assert overlap_regression_loss(DQ, DR, overlap).item() == pytest.approx(1.3, abs=1e-6)
    mean = overlap_regression_loss(DQ, DR, overlap, reduction="mean")
    assert mean.item() == pytest.approx(1.3 / 6, abs=1e-6)


def test_overlap_loss_is_zero_when_similarity_equals_overlap_and_pulls_towards_it():
    overlap = similarity(DQ, DR).detach()
    assert overlap_regression_loss(DQ, DR, overlap).item() == pytest.approx(0.0, abs=1e-7)
    dq = DQ.clone().requires_grad_(True)
    target = torch.ones(2, 3)  # everything overlaps: descriptors must move closer
    loss = overlap_regression_loss(dq, DR, target)
    loss.backward()
    with torch.no_grad():
        after = overlap_regression_loss(dq - 0.01 * dq.grad, DR, target)
    assert after < loss


def test_overlap_loss_errors():
    with pytest.raises(ValueError, match=r"overlap must be \[2, 3\]"):
        overlap_regression_loss(DQ, DR, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="reduction"):
        overlap_regression_loss(DQ, DR, torch.zeros(2, 3), reduction="max")


Q = torch.tensor([[1.0, 0.0]])
R = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8], [0.0, -1.0]])
# positives: r0 (d=0) and r3 (d=2); negatives: r1 (d=2) and r2 (d=0.8), d = squared distance
OVERLAP = torch.tensor([[0.9, 0.1, 0.2, 0.4]])


def test_lazy_triplet_known_value():
    # closest positive d=0; max over negatives of [m1 + 0 - d_neg]_+ = max(1-2, 1-0.8, 0) = 0.2
    assert lazy_quadruplet_loss(Q, R, OVERLAP, margin1=1.0).item() == pytest.approx(0.2, abs=1e-6)
    assert lazy_quadruplet_loss(Q, R, OVERLAP, margin1=0.5).item() == pytest.approx(0.0, abs=1e-6)


def test_lazy_quadruplet_known_value():
    other = torch.tensor([[-1.0, 0.0]])  # d(other, r1) = 2, d(other, r2) = 1.6^2 + 0.8^2 = 3.2
    loss = lazy_quadruplet_loss(Q, R, OVERLAP, other, margin1=1.0, margin2=2.5)
    assert loss.item() == pytest.approx(0.2 + 0.5, abs=1e-5)


def test_queries_without_positives_or_negatives_are_skipped():
    q = torch.cat([Q, torch.tensor([[0.0, 1.0]])])
    overlap = torch.cat([OVERLAP, torch.zeros(1, 4)])  # second query: no positive
    assert lazy_quadruplet_loss(q, R, overlap, margin1=1.0).item() == pytest.approx(0.2, abs=1e-6)
    dq = q.clone().requires_grad_(True)
    none = lazy_quadruplet_loss(dq, R, torch.zeros(2, 4))
    none.backward()
    assert none.item() == 0.0 and dq.grad is not None


def test_batch_all_triplet_known_value():
    from model.losses import batch_all_triplet_loss

    # triplets (p, n) with d = squared distance: (r0 d=0, r1 d=2), (r0, r2 d=0.8), (r3 d=2, r1), (r3, r2)
    # hinges at m = 1: [1 + 0 - 2]_+ = 0, 1 - 0.8 = 0.2, 1 + 2 - 2 = 1, 1 + 2 - 0.8 = 2.2; the mean over the
    # three active ones is 3.4 / 3 (the lazy form keeps only the closest positive: 0.2)
    assert batch_all_triplet_loss(Q, R, OVERLAP, margin=1.0).item() == pytest.approx(3.4 / 3, abs=1e-5)
    # at m = 0.5 only (r3, r1) = 0.5 and (r3, r2) = 1.7 stay active
    assert batch_all_triplet_loss(Q, R, OVERLAP, margin=0.5).item() == pytest.approx(1.1, abs=1e-5)


def test_batch_all_triplet_without_active_triplets_is_zero_with_gradient():
    from model.losses import batch_all_triplet_loss

    dq = Q.clone().requires_grad_(True)
    loss = batch_all_triplet_loss(dq, R, torch.zeros(1, 4))  # no positive at all
    loss.backward()
    assert loss.item() == 0.0 and dq.grad is not None
    with pytest.raises(ValueError):
        batch_all_triplet_loss(Q, R, torch.zeros(1, 3))


def test_triplet_shape_errors():
    with pytest.raises(ValueError):
        lazy_quadruplet_loss(Q, R, torch.zeros(1, 3))
    with pytest.raises(ValueError, match="d_other"):
        lazy_quadruplet_loss(Q, R, OVERLAP, torch.zeros(2, 2))


def test_overlap_cosine_loss_hand_worked():
    from model.losses import overlap_cosine_loss

    dq = torch.tensor([[2.0, 0.0]])
    dr = torch.tensor([[1.0, 0.0], [0.0, 3.0], [-1.0, 0.0]])  # cos = 1, 0, -1 -> clipped 1, 0, 0
    overlap = torch.tensor([[0.5, 0.0, 0.0]])
    assert float(overlap_cosine_loss(dq, dr, overlap, reduction="sum")) == pytest.approx(0.5)
    assert float(overlap_cosine_loss(dq, dr, overlap)) == pytest.approx(0.5 / 3)


def test_overlap_cosine_loss_leaves_orthogonal_or_opposite_negatives_alone():
    from model.losses import overlap_cosine_loss

    dq = torch.tensor([[1.0, 0.2]], requires_grad=True)
    dr = torch.tensor([[-1.0, 0.1]])  # cos < 0 and overlap 0: already where the loss wants it
    overlap_cosine_loss(dq, dr, torch.zeros(1, 1)).backward()
    assert torch.count_nonzero(dq.grad) == 0


def test_overlap_listwise_loss_hand_worked():
    from model.losses import overlap_listwise_loss

    dq = torch.tensor([[1.0, 0.0]])
    dr = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # cos 1 and 0
    overlap = torch.tensor([[0.6, 0.2]])  # target distribution 0.75 / 0.25
    t = 0.5
    log_q = torch.log_softmax(torch.tensor([1.0 / t, 0.0]), dim=0)
    expected = -(0.75 * log_q[0] + 0.25 * log_q[1])
    assert float(overlap_listwise_loss(dq, dr, overlap, temperature=t)) == pytest.approx(float(expected))


def test_overlap_listwise_loss_prefers_the_order_of_the_overlaps():
    from model.losses import overlap_listwise_loss

    dq = torch.tensor([[1.0, 0.0]])
    right = torch.tensor([[1.0, 0.1], [0.0, 1.0]])  # the high-overlap reference is the more similar one
    wrong = right.flip(0)
    overlap = torch.tensor([[0.7, 0.0]])
    assert overlap_listwise_loss(dq, right, overlap) < overlap_listwise_loss(dq, wrong, overlap)


def test_overlap_listwise_loss_skips_queries_without_overlap_and_excludes_the_diagonal():
    from model.losses import overlap_listwise_loss

    d = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0]], requires_grad=True)
    overlap = torch.tensor([[1.0, 0.5, 0.0], [0.5, 1.0, 0.0], [0.0, 0.0, 1.0]])
    loss = overlap_listwise_loss(d, d, overlap, exclude_diagonal=True)
    # rows 0 and 1 each have one partner with overlap (each other): only row 2 has none and is skipped
    cos01 = float(torch.nn.functional.cosine_similarity(d[0].detach(), d[1].detach(), dim=0))
    cos02, cos12 = 0.0, float(torch.nn.functional.cosine_similarity(d[1].detach(), d[2].detach(), dim=0))
    t = 0.1
    row0 = -torch.log_softmax(torch.tensor([cos01 / t, cos02 / t]), dim=0)[0]
    row1 = -torch.log_softmax(torch.tensor([cos01 / t, cos12 / t]), dim=0)[0]
    assert float(loss) == pytest.approx(float((row0 + row1) / 2), rel=1e-5)
    loss.backward()
    assert torch.isfinite(d.grad).all() and d.grad.abs().sum() > 0
    zero = torch.zeros(3, 3)
    assert float(overlap_listwise_loss(d, d, zero, exclude_diagonal=True)) == 0.0


def test_overlap_listwise_loss_errors():
    from model.losses import overlap_listwise_loss

    with pytest.raises(ValueError, match="temperature"):
        overlap_listwise_loss(DQ, DR, torch.zeros(2, 3), temperature=0.0)
    with pytest.raises(ValueError, match="exclude_diagonal"):
        overlap_listwise_loss(DQ, DR, torch.zeros(2, 3), exclude_diagonal=True)
    with pytest.raises(ValueError, match="overlap must be"):
        overlap_listwise_loss(DQ, DR, torch.zeros(3, 3))
