"""Semantic segmentation metrics from a confusion matrix (mIoU, mAcc), with ignore label 255.

Two mIoU conventions are reported, explicitly:

* ``miou`` averages over the classes **present** in the ground truth (the standard benchmark
  convention, used by the ScanNet benchmark and most papers);
* ``miou_all`` divides the sum by **all** K classes, absent ones counting 0 — what OpenScene's
  evaluation code does, needed to compare with its published numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np

IGNORE_INDEX = 255


@dataclass(frozen=True)
class SegmentationScores:
    """Scores of one evaluation.

    Attributes:
        class_names: the K class names.
        iou: (K,) per-class IoU (NaN for classes absent from both prediction and ground truth).
        accuracy: (K,) per-class recall (NaN for classes absent from the ground truth).
        present: (K,) bool, class occurs in the ground truth.
        miou, macc: means over the present classes.
        miou_all, macc_all: sums over present classes divided by K (OpenScene's convention).
        overall_accuracy: share of labelled points classified correctly.
        num_points: labelled points evaluated.
    """

    class_names: tuple[str, ...]
    iou: np.ndarray
    accuracy: np.ndarray
    present: np.ndarray
    miou: float
    macc: float
    miou_all: float
    macc_all: float
    overall_accuracy: float
    num_points: int

    def subset(self, names: Sequence[str]) -> tuple[float, float]:
        """(mIoU, mAcc) over the present classes among ``names`` (e.g. NYU40 head/common/tail)."""
        index = [self.class_names.index(n) for n in names if n in self.class_names]
        mask = np.zeros(len(self.class_names), bool)
        mask[index] = True
        mask &= self.present
        if not mask.any():
            return float("nan"), float("nan")
        return float(np.mean(self.iou[mask])), float(np.mean(self.accuracy[mask]))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (per-class values keyed by name)."""
        return {
            "miou": self.miou,
            "macc": self.macc,
            "miou_all": self.miou_all,
            "macc_all": self.macc_all,
            "overall_accuracy": self.overall_accuracy,
            "num_points": self.num_points,
            "per_class": {
                name: {
                    "iou": None if np.isnan(i) else float(i),
                    "accuracy": None if np.isnan(a) else float(a),
                    "present": bool(p),
                }
                for name, i, a, p in zip(self.class_names, self.iou, self.accuracy, self.present)
            },
        }


class ConfusionMatrix:
    """Accumulates a K×K confusion matrix (rows: ground truth, columns: prediction).

    Points that got no prediction at all (the fused 2D teacher's unseen points) can be counted
    with :meth:`update_missed`: they are misses of their ground-truth class (in its accuracy's
    denominator and its IoU's union) without being a false positive of any class — OpenScene's
    ``mark_no_feature_to_unknown``, which predicts a non-class (256) for them.
    """

    def __init__(self, class_names: Sequence[str], ignore_index: int = IGNORE_INDEX) -> None:
        if not class_names:
            raise ValueError("class_names must not be empty")
        self.class_names = tuple(class_names)
        self.ignore_index = ignore_index
        self.matrix = np.zeros((len(self.class_names), len(self.class_names)), np.int64)
        self.missed = np.zeros(len(self.class_names), np.int64)

    @property
    def num_classes(self) -> int:
        """K."""
        return len(self.class_names)

    def update(self, predictions: Any, labels: Any) -> None:
        """Adds (N,) integer predictions against (N,) labels; labels ``ignore_index`` are skipped.

        Raises:
            ValueError: mismatched lengths, or values outside 0..K-1 (other than the ignore label).
        """
        pred = np.asarray(predictions).reshape(-1).astype(np.int64)
        gt = np.asarray(labels).reshape(-1).astype(np.int64)
        if pred.shape != gt.shape:
            raise ValueError(f"predictions ({pred.shape[0]}) and labels ({gt.shape[0]}) differ")
        keep = gt != self.ignore_index
        pred, gt = pred[keep], gt[keep]
        k = self.num_classes
        self._check_range("labels", gt)
        self._check_range("predictions", pred)
        self.matrix += np.bincount(gt * k + pred, minlength=k * k).reshape(k, k)

    def update_missed(self, labels: Any) -> None:
        """Adds (N,) labels of points that received no prediction (ignore labels are skipped).

        Raises:
            ValueError: values outside 0..K-1 (other than the ignore label).
        """
        gt = np.asarray(labels).reshape(-1).astype(np.int64)
        gt = gt[gt != self.ignore_index]
        self._check_range("labels", gt)
        self.missed += np.bincount(gt, minlength=self.num_classes)

    def _check_range(self, name: str, values: np.ndarray) -> None:
        k = self.num_classes
        if values.size and (values.min() < 0 or values.max() >= k):
            raise ValueError(
                f"{name} must be in 0..{k - 1} (or {self.ignore_index} = ignore), "
                f"got {values.min()}..{values.max()}"
            )

    def merge(self, other: ConfusionMatrix) -> None:
        """Adds another matrix of the same classes (e.g. from another process)."""
        if other.class_names != self.class_names:
            raise ValueError("cannot merge confusion matrices of different classes")
        self.matrix += other.matrix
        self.missed += other.missed

    def scores(
        self, matrix: Optional[np.ndarray] = None, missed: Optional[np.ndarray] = None
    ) -> SegmentationScores:
        """The metrics of the accumulated matrix (and misses; see the class docstring)."""
        m = self.matrix if matrix is None else matrix
        if missed is None:
            missed = self.missed if matrix is None else np.zeros(self.num_classes, np.int64)
        tp = np.diag(m).astype(np.float64)
        gt = m.sum(axis=1).astype(np.float64) + missed
        pred = m.sum(axis=0).astype(np.float64)
        union = gt + pred - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(union > 0, tp / union, np.nan)
            acc = np.where(gt > 0, tp / gt, np.nan)
        present = gt > 0
        k = self.num_classes
        total = float(gt.sum())
        return SegmentationScores(
            class_names=self.class_names,
            iou=iou,
            accuracy=acc,
            present=present,
            miou=float(np.mean(iou[present])) if present.any() else float("nan"),
            macc=float(np.mean(acc[present])) if present.any() else float("nan"),
            miou_all=float(np.nansum(iou[present]) / k),
            macc_all=float(np.nansum(acc[present]) / k),
            overall_accuracy=float(tp.sum() / total) if total else float("nan"),
            num_points=int(total),
        )
