"""Confusion-matrix metrics against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from ggsd.eval.metrics import ConfusionMatrix


def test_scores_by_hand():
    cm = ConfusionMatrix(["a", "b", "c"])
    labels = np.array([0, 0, 1, 1, 255, 0])
    preds = np.array([0, 1, 1, 1, 2, 0])
    cm.update(preds, labels)
    s = cm.scores()
    # class a: tp 2, gt 3, pred 2 -> iou 2/3, acc 2/3; b: tp 2, gt 2, pred 3 -> iou 2/3, acc 1
    np.testing.assert_allclose(s.iou[:2], [2 / 3, 2 / 3])
    assert np.isnan(s.iou[2]) and not s.present[2]
    assert s.miou == pytest.approx(2 / 3)
    assert s.macc == pytest.approx((2 / 3 + 1) / 2)
    assert s.miou_all == pytest.approx((4 / 3) / 3)
    assert s.num_points == 5 and s.overall_accuracy == pytest.approx(4 / 5)
    assert s.subset(["b"]) == (pytest.approx(2 / 3), pytest.approx(1.0))
    assert s.to_dict()["per_class"]["c"]["iou"] is None


def test_bad_values_rejected():
    cm = ConfusionMatrix(["a", "b"])
    with pytest.raises(ValueError, match=r"labels must be in 0\.\.1"):
        cm.update([0], [7])
    with pytest.raises(ValueError, match="differ"):
        cm.update([0, 1], [0])
    with pytest.raises(ValueError, match="empty"):
        ConfusionMatrix([])


def test_merge_adds():
    a, b = ConfusionMatrix(["x", "y"]), ConfusionMatrix(["x", "y"])
    a.update([0, 1], [0, 1])
    b.update([1], [0])
    a.merge(b)
    assert a.matrix.tolist() == [[1, 1], [0, 1]]


def test_missed_points_count_against_their_class_only():
    # OpenScene's mark_no_feature_to_unknown: an unseen point is a miss of its class, no one's
    # false positive.
    cm = ConfusionMatrix(["a", "b"])
    cm.update([0, 1], [0, 1])
    cm.update_missed([0, 0, 255])
    s = cm.scores()
    np.testing.assert_allclose(s.iou, [1 / 3, 1.0])
    np.testing.assert_allclose(s.accuracy, [1 / 3, 1.0])
    assert s.num_points == 4 and s.overall_accuracy == pytest.approx(2 / 4)
    with pytest.raises(ValueError, match=r"labels must be in 0\.\.1"):
        cm.update_missed([5])
    other = ConfusionMatrix(["a", "b"])
    other.update_missed([1])
    cm.merge(other)
    assert cm.missed.tolist() == [2, 1]
