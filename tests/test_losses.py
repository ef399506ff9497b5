"""GGSD losses against direct, loop-based computations."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from ggsd import losses


@pytest.fixture
def batch():
    g = torch.Generator().manual_seed(0)
    n, c = 200, 16
    f3d = torch.randn(n, c, generator=g, dtype=torch.float64, requires_grad=True)
    mask = torch.rand(n, generator=g) < 0.6
    f2d = torch.randn(int(mask.sum()), c, generator=g, dtype=torch.float64)
    sp = torch.randint(0, 25, (n,), generator=g)
    return f3d, f2d, mask, sp


def test_pixel_point_loss_matches_definition(batch):
    f3d, f2d, mask, _ = batch
    expected = sum(
        1 - F.cosine_similarity(f3d[i : i + 1], f2d[j : j + 1]).item()
        for j, i in enumerate(torch.nonzero(mask).squeeze(1).tolist())
    ) / len(f2d)
    assert losses.pixel_point_loss(f3d, f2d, mask).item() == pytest.approx(expected, rel=1e-10)


def test_pixel_point_loss_zero_at_perfect_student(batch):
    _, f2d, mask, _ = batch
    student = torch.zeros(len(mask), f2d.shape[1], dtype=f2d.dtype)
    student[mask] = 3.0 * f2d
    assert losses.pixel_point_loss(student, f2d, mask).item() == pytest.approx(0.0, abs=1e-12)


def test_pixel_point_loss_checks_lengths(batch):
    f3d, f2d, mask, _ = batch
    with pytest.raises(ValueError, match="mask selects"):
        losses.pixel_point_loss(f3d, f2d[:-1], mask)


def test_superpoint_loss_matches_loops(batch):
    f3d, f2d, mask, sp = batch
    full2d = torch.zeros_like(f3d)
    full2d[mask] = f2d
    terms = []
    for s in sp.unique().tolist():
        members = sp == s
        seen = members & mask
        if not seen.any():
            continue
        m3 = f3d[members].mean(0, keepdim=True)
        m2 = full2d[seen].mean(0, keepdim=True)
        terms.append(1 - F.cosine_similarity(m3, m2).item())
    got = losses.superpoint_loss(f3d, f2d, mask, sp)
    assert got.item() == pytest.approx(sum(terms) / len(terms), rel=1e-10)
    got.backward()
    assert f3d.grad is not None and torch.isfinite(f3d.grad).all()


def test_vote_majority_and_ties():
    labels = torch.tensor([0, 1, 1, 2, 2, 0, 3])
    sp = torch.tensor([0, 0, 0, 1, 1, 1, 2])
    voted = losses.superpoint_vote(labels, sp, num_classes=4)
    # superpoint 1 has 2,2,0 -> 2; superpoint 2 single point keeps 3.
    assert voted.tolist() == [1, 1, 1, 2, 2, 2, 3]
    tie = losses.superpoint_vote(torch.tensor([3, 1]), torch.tensor([0, 0]), num_classes=4)
    assert tie.tolist() == [1, 1]


def test_vote_only_valid_points_vote():
    labels = torch.tensor([0, 0, 1])
    sp = torch.tensor([0, 0, 0])
    valid = torch.tensor([False, False, True])
    assert losses.superpoint_vote(labels, sp, 2, valid=valid).tolist() == [1, 1, 1]


def test_self_distillation_is_cross_entropy_over_cosines():
    g = torch.Generator().manual_seed(1)
    f = torch.randn(50, 8, generator=g)
    t = F.normalize(torch.randn(5, 8, generator=g), dim=1)
    y = torch.randint(0, 5, (50,), generator=g)
    logits = F.normalize(f, dim=1) @ t.T / 0.01
    expected = F.cross_entropy(logits, y)
    assert losses.self_distillation_loss(f, t, y, 0.01).item() == pytest.approx(expected.item())
    assert losses.pseudo_labels(f, t).tolist() == logits.argmax(1).tolist()


def test_losses_without_supervision_are_zero_but_differentiable():
    f = torch.randn(4, 3, requires_grad=True)
    none = torch.zeros(4, dtype=torch.bool)
    out = losses.pixel_point_loss(f, torch.zeros(0, 3), none)
    out = out + losses.superpoint_loss(f, torch.zeros(0, 3), none, torch.zeros(4, dtype=torch.long))
    out = out + losses.self_distillation_loss(f, torch.eye(3), torch.full((4,), -100))
    out.backward()
    assert out.item() == 0.0


def test_vote_superpoint_without_voters_is_ignored():
    labels = torch.tensor([0, 1, 1])
    sp = torch.tensor([0, 1, 1])
    valid = torch.tensor([False, True, False])
    assert losses.superpoint_vote(labels, sp, 2, valid=valid).tolist() == [-100, 1, 1]
