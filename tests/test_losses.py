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


# --- bad input (issue #17) -------------------------------------------------------------------


def test_vote_ignores_labels_equal_to_ignore_index():
    # -1 used to count as class K-1 of the previous superpoint and flip superpoint 0 to 2.
    labels = torch.tensor([1, 2, 0, -1, -1, 0])
    sp = torch.tensor([0, 0, 0, 1, 1, 1])
    voted = losses.superpoint_vote(labels, sp, 3, ignore_index=-1)
    assert voted.tolist() == [0, 0, 0, 0, 0, 0]
    # A superpoint whose only labels are ignored gets ignore_index.
    voted = losses.superpoint_vote(torch.tensor([1, -1]), torch.tensor([0, 1]), 3, ignore_index=-1)
    assert voted.tolist() == [1, -1]


@pytest.mark.parametrize("bad", [3, -1, -7])
def test_vote_refuses_labels_out_of_range(bad):
    # A label equal to K used to empty the next superpoint.
    labels = torch.tensor([0, bad, 1, 1])
    with pytest.raises(
        ValueError, match=rf"labels must be in 0\.\.2 or ignore_index -100, got {bad}"
    ):
        losses.superpoint_vote(labels, torch.tensor([0, 0, 1, 1]), 3)


def test_vote_handles_sparse_and_refuses_negative_ids():
    labels = torch.tensor([1, 1, 0, 2])
    dense = losses.superpoint_vote(labels, torch.tensor([0, 0, 1, 1]), 3)
    sparse = losses.superpoint_vote(labels, torch.tensor([10**12, 10**12, 5, 5]), 3)
    assert sparse.tolist() == dense.tolist()
    with pytest.raises(ValueError, match="superpoint_ids must be >= 0"):
        losses.superpoint_vote(labels, torch.tensor([0, -2, 1, 1]), 3)


def test_superpoint_loss_with_huge_ids_needs_no_huge_buffer(batch):
    f3d, f2d, mask, sp = batch
    expected = losses.superpoint_loss(f3d, f2d, mask, sp)
    # An id of 10^12 used to allocate a (10^12, C) buffer.
    got = losses.superpoint_loss(f3d, f2d, mask, sp * 10**10 + 7)
    assert got.item() == pytest.approx(expected.item(), rel=1e-12)


@pytest.mark.parametrize("where", ["features_3d", "features_2d"])
def test_nan_features_are_refused_when_asked(batch, where):
    f3d, f2d, mask, sp = batch
    f3d, f2d = f3d.detach().clone(), f2d.clone()
    (f3d if where == "features_3d" else f2d)[3, 1] = float("nan")
    with pytest.raises(ValueError, match=f"{where} must be finite, found NaN/inf in row 3"):
        losses.pixel_point_loss(f3d, f2d, mask, check_finite=True)
    with pytest.raises(ValueError, match=f"{where} must be finite"):
        losses.superpoint_loss(f3d, f2d, mask, sp, check_finite=True)


def test_nan_in_self_distillation_and_pseudo_labels_is_refused_when_asked():
    f = torch.randn(6, 4)
    f[2, 0] = float("inf")
    t = torch.eye(4)
    y = torch.zeros(6, dtype=torch.long)
    with pytest.raises(ValueError, match=r"features_3d must be finite.*row 2"):
        losses.self_distillation_loss(f, t, y, check_finite=True)
    with pytest.raises(ValueError, match=r"features must be finite.*row 2"):
        losses.pseudo_labels(f, t, check_finite=True)
    t_bad = t.clone()
    t_bad[1, 1] = float("nan")
    with pytest.raises(ValueError, match=r"text_embeddings must be finite.*row 1"):
        losses.pseudo_labels(torch.randn(6, 4), t_bad, check_finite=True)


def test_check_finite_environment_switch(monkeypatch, batch):
    f3d, f2d, mask, _ = batch
    f2d = f2d.clone()
    f2d[0, 0] = float("nan")
    assert torch.isnan(losses.pixel_point_loss(f3d, f2d, mask))  # unchecked by default
    monkeypatch.setattr(losses, "CHECK_FINITE", True)
    with pytest.raises(ValueError, match="features_2d must be finite"):
        losses.pixel_point_loss(f3d, f2d, mask)


@pytest.mark.parametrize("temperature", [0.0, -0.01, float("nan"), float("inf")])
def test_temperature_must_be_finite_and_positive(temperature):
    f, t = torch.randn(5, 3), torch.eye(3)
    y = torch.zeros(5, dtype=torch.long)
    with pytest.raises(ValueError, match="temperature must be finite and > 0"):
        losses.self_distillation_loss(f, t, y, temperature)
    with pytest.raises(ValueError, match="temperature must be finite and > 0"):
        losses.text_logits(f, t, temperature)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (
            lambda f, m, s: losses.pixel_point_loss(f, torch.zeros(3, 5), m),
            "features_2d must have 4",
        ),
        (
            lambda f, m, s: losses.pixel_point_loss(f, torch.zeros(3, 4), m[:-1]),
            r"mask must have shape \(10,\)",
        ),
        (
            lambda f, m, s: losses.pixel_point_loss(f, torch.zeros(3, 4), m.long()),
            "mask must be a bool",
        ),
        (
            lambda f, m, s: losses.pixel_point_loss(f[0], torch.zeros(3, 4), m),
            r"features_3d must have shape \(N, C\)",
        ),
        (
            lambda f, m, s: losses.superpoint_loss(f, torch.zeros(3, 4), m, s[:5]),
            r"superpoint_ids must have shape \(10,\)",
        ),
        (
            lambda f, m, s: losses.superpoint_loss(f, torch.zeros(3, 4), m, s.float()),
            "superpoint_ids must be an integer",
        ),
        (
            lambda f, m, s: losses.superpoint_loss(f, torch.zeros(2, 4), m, s),
            "features_2d has 2 rows but mask selects 3",
        ),
        (
            lambda f, m, s: losses.self_distillation_loss(f, torch.eye(3), s),
            "text_embeddings must have 4 channels",
        ),
        (
            lambda f, m, s: losses.self_distillation_loss(f, torch.eye(4), s[:3]),
            r"targets must have shape \(10,\)",
        ),
        (
            lambda f, m, s: losses.self_distillation_loss(f, torch.eye(4), s + 4),
            r"targets must be in 0\.\.3",
        ),
        (
            lambda f, m, s: losses.self_distillation_loss(f.long(), torch.eye(4), s),
            "features_3d must be a floating",
        ),
    ],
)
def test_shape_and_dtype_errors_name_the_argument(call, match):
    f = torch.randn(10, 4)
    m = torch.zeros(10, dtype=torch.bool)
    m[:3] = True
    s = torch.zeros(10, dtype=torch.long)
    with pytest.raises((ValueError, TypeError), match=match):
        call(f, m, s)
