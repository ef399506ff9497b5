"""The GGSD losses (paper §3.3–3.4), as pure functions on per-point tensors.

Shapes: N points of a batch (all scenes concatenated), C feature channels, S superpoints (ids made
unique across the batch), K text classes. Features need not be normalised: every loss compares
directions (cosine), as OpenScene does.

Validation: shapes, dtypes, the temperature and the ranges of ids and labels are always checked
(a ``ValueError`` / ``TypeError`` naming the argument). Finiteness is not, by default: on a GPU
``torch.isfinite(x).all()`` is a device sync per call. The inputs that come from files are
checked by the readers (:mod:`ggsd.data.openscene`), and the training loop checks the loss value
once per step (:mod:`ggsd.train.guard`). Pass ``check_finite=True`` (or set the environment
variable ``GGSD_CHECK_FINITE=1``) to check every floating input here as well, e.g. to find which
term produced a NaN.
"""

from __future__ import annotations

import math
import os
from typing import Optional

import torch
import torch.nn.functional as F

#: ``GGSD_CHECK_FINITE=1``: every loss checks its floating inputs for NaN/inf (debugging).
CHECK_FINITE = os.environ.get("GGSD_CHECK_FINITE", "") not in ("", "0")


def _tensor(name: str, x: object) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    return x


def _features(
    name: str,
    x: object,
    rows: Optional[int] = None,
    channels: Optional[int] = None,
    check_finite: bool = False,
) -> torch.Tensor:
    """A floating (rows, channels) tensor; NaN/inf refused when ``check_finite``."""
    t = _tensor(name, x)
    if t.ndim != 2:
        raise ValueError(f"{name} must have shape (N, C), got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if rows is not None and t.shape[0] != rows:
        raise ValueError(f"{name} must have {rows} rows, got shape {tuple(t.shape)}")
    if channels is not None and t.shape[1] != channels:
        raise ValueError(
            f"{name} must have {channels} channels like the other features, got "
            f"shape {tuple(t.shape)}"
        )
    if (check_finite or CHECK_FINITE) and t.numel() and not bool(torch.isfinite(t).all()):
        bad = int(torch.nonzero(~torch.isfinite(t).all(dim=1))[0, 0])
        raise ValueError(f"{name} must be finite, found NaN/inf in row {bad}")
    return t


def _vector(name: str, x: object, length: int, kind: str) -> torch.Tensor:
    """An (length,) bool (``kind="bool"``) or integer (``kind="int"``) tensor."""
    t = _tensor(name, x)
    if t.ndim != 1 or t.shape[0] != length:
        raise ValueError(f"{name} must have shape ({length},), got {tuple(t.shape)}")
    if kind == "bool" and t.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor, got {t.dtype}")
    if kind == "int" and (t.is_floating_point() or t.is_complex() or t.dtype == torch.bool):
        raise TypeError(f"{name} must be an integer tensor, got {t.dtype}")
    return t


def _temperature(value: float) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"temperature must be a number, got {type(value).__name__}") from None
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"temperature must be finite and > 0, got {value}")
    return number


def compact_ids(superpoint_ids: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Superpoint ids as indices ``0..S-1`` and S.

    Ids must be >= 0. Ids below N (the number of points, so dense ones: collated batches) are
    used as they are, with S = max + 1; larger (sparse) ids are renumbered with
    ``torch.unique``, so an id of 10^12 costs no 10^12-row buffer.

    Raises:
        ValueError: a negative id.
    """
    n = superpoint_ids.shape[0]
    if n == 0:
        return superpoint_ids.long(), 0
    low, high = (int(v) for v in torch.aminmax(superpoint_ids))  # one sync
    if low < 0:
        raise ValueError(f"superpoint_ids must be >= 0, got {low}")
    if high < n:
        return superpoint_ids.long(), high + 1
    unique, inverse = torch.unique(superpoint_ids, return_inverse=True)
    return inverse, int(unique.numel())


def pixel_point_loss(
    features_3d: torch.Tensor,
    features_2d: torch.Tensor,
    mask: torch.Tensor,
    *,
    check_finite: bool = False,
) -> torch.Tensor:
    """L_p = 1 − cos(F2D, F3D), averaged over the points that have a fused 2D feature.

    Args:
        features_3d: (N, C) float student features of every point.
        features_2d: (M, C) float fused teacher features of the points where ``mask`` is true,
            in ascending point order (the OpenScene file layout).
        mask: (N,) bool, which points have a 2D feature (M of them).
        check_finite: refuse NaN/inf features (a device sync; see the module doc).

    Returns:
        Scalar loss; 0 when no point has a feature (so a batch without views contributes nothing).

    Raises:
        ValueError / TypeError: shapes or dtypes that do not fit (naming the argument).
    """
    features_3d = _features("features_3d", features_3d, check_finite=check_finite)
    n, c = features_3d.shape
    mask = _vector("mask", mask, n, "bool")
    features_2d = _features("features_2d", features_2d, channels=c, check_finite=check_finite)
    student = features_3d[mask]
    if student.shape[0] != features_2d.shape[0]:
        raise ValueError(
            f"features_2d has {features_2d.shape[0]} rows but mask selects {student.shape[0]}"
        )
    if student.shape[0] == 0:
        return features_3d.sum() * 0.0
    cos = F.cosine_similarity(student, features_2d.to(student.dtype), dim=1)
    return (1.0 - cos).mean()


def scatter_mean(
    values: torch.Tensor, index: torch.Tensor, size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-group means of ``values`` (R, C) over ``index`` (R,) in 0..size-1.

    Returns:
        ``(means (size, C), counts (size,))``; groups with no member have mean 0 and count 0.
    """
    sums = values.new_zeros((size, values.shape[1])).index_add_(0, index, values)
    counts = torch.zeros(size, dtype=values.dtype, device=values.device)
    counts.index_add_(0, index, torch.ones_like(index, dtype=values.dtype))
    return sums / counts.clamp(min=1).unsqueeze(1), counts


def superpoint_loss(
    features_3d: torch.Tensor,
    features_2d: torch.Tensor,
    mask: torch.Tensor,
    superpoint_ids: torch.Tensor,
    *,
    check_finite: bool = False,
) -> torch.Tensor:
    """L_sp = 1 − cos(mean_sp F2D, mean_sp F3D) (paper Eq. 2–3).

    The 2D mean of a superpoint runs over its points that have a fused feature, the 3D mean over
    all its points; the loss averages over superpoints with at least one 2D feature.

    Args:
        features_3d: (N, C) float student features.
        features_2d: (M, C) float fused teacher features of the masked points.
        mask: (N,) bool, M of them true.
        superpoint_ids: (N,) integer ids >= 0, unique across the scenes of the batch (sparse
            ids are renumbered, see :func:`compact_ids`).
        check_finite: refuse NaN/inf features (a device sync; see the module doc).

    Raises:
        ValueError / TypeError: shapes, dtypes or negative ids (naming the argument).
    """
    features_3d = _features("features_3d", features_3d, check_finite=check_finite)
    n, c = features_3d.shape
    mask = _vector("mask", mask, n, "bool")
    superpoint_ids = _vector("superpoint_ids", superpoint_ids, n, "int")
    features_2d = _features("features_2d", features_2d, channels=c, check_finite=check_finite)
    if features_2d.shape[0] != int(mask.sum()):
        raise ValueError(
            f"features_2d has {features_2d.shape[0]} rows but mask selects {int(mask.sum())}"
        )
    index, size = compact_ids(superpoint_ids)
    mean_3d, _ = scatter_mean(features_3d, index, size)
    mean_2d, count_2d = scatter_mean(features_2d.to(features_3d.dtype), index[mask], size)
    seen = count_2d > 0
    if not bool(seen.any()):
        return features_3d.sum() * 0.0
    cos = F.cosine_similarity(mean_3d[seen], mean_2d[seen], dim=1)
    return (1.0 - cos).mean()


def text_logits(
    features: torch.Tensor,
    text_embeddings: torch.Tensor,
    temperature: float = 1.0,
    *,
    check_finite: bool = False,
) -> torch.Tensor:
    """(N, K) cosine similarities between point features and text embeddings, / temperature.

    Args:
        features: (N, C) float point features.
        text_embeddings: (K, C) float text embeddings (any norm).
        temperature: finite > 0.
        check_finite: refuse NaN/inf inputs (a device sync; see the module doc).
    """
    features = _features("features", features, check_finite=check_finite)
    text_embeddings = _features(
        "text_embeddings", text_embeddings, channels=features.shape[1], check_finite=check_finite
    )
    if text_embeddings.shape[0] == 0:
        raise ValueError("text_embeddings must have at least one row (class)")
    temperature = _temperature(temperature)
    f = F.normalize(features.float(), dim=1)
    t = F.normalize(text_embeddings.float().to(f.device), dim=1)
    return f @ t.T / temperature


def pseudo_labels(
    features: torch.Tensor, text_embeddings: torch.Tensor, *, check_finite: bool = False
) -> torch.Tensor:
    """(N,) int64 argmax over classes of the point–text similarity (paper Eq. 4).

    NaN features would give class 0 everywhere: pass ``check_finite=True`` where the features
    are not known to be finite.
    """
    return text_logits(features, text_embeddings, check_finite=check_finite).argmax(dim=1)


def superpoint_vote(
    labels: torch.Tensor,
    superpoint_ids: torch.Tensor,
    num_classes: int,
    valid: Optional[torch.Tensor] = None,
    ignore_index: int = -100,
) -> torch.Tensor:
    """Replaces every point's label by the majority label of its superpoint (paper §3.4).

    Args:
        labels: (N,) integer labels in 0..num_classes-1; points labelled ``ignore_index`` do
            not vote (they still receive their superpoint's result).
        superpoint_ids: (N,) integer ids >= 0 (sparse ids are renumbered).
        num_classes: K >= 1.
        valid: optional (N,) bool; only valid points vote (all points receive the result).
        ignore_index: the label that does not vote, and the result of a superpoint without a
            voter.

    Returns:
        (N,) int64 voted labels. Ties go to the smallest class id (deterministic).

    Raises:
        ValueError: a label outside 0..K-1 that is not ``ignore_index``, a negative id, or
            shapes that do not fit.
    """
    if isinstance(num_classes, bool) or not isinstance(num_classes, int) or num_classes < 1:
        raise ValueError(f"num_classes must be an int >= 1, got {num_classes!r}")
    labels = _tensor("labels", labels)
    if labels.ndim != 1:
        raise ValueError(f"labels must have shape (N,), got {tuple(labels.shape)}")
    n = labels.shape[0]
    labels = _vector("labels", labels, n, "int").long()
    superpoint_ids = _vector("superpoint_ids", superpoint_ids, n, "int")
    if valid is not None:
        valid = _vector("valid", valid, n, "bool")
    if n == 0:
        return labels.clone()
    ignored = labels == ignore_index
    out_of_range = ((labels < 0) | (labels >= num_classes)) & ~ignored
    if bool(out_of_range.any()):
        bad = int(torch.nonzero(out_of_range)[0, 0])
        raise ValueError(
            f"labels must be in 0..{num_classes - 1} or ignore_index {ignore_index}, got "
            f"{int(labels[bad])} at point {bad}"
        )
    index, size = compact_ids(superpoint_ids)
    voters = (~ignored).to(torch.float32)
    if valid is not None:
        voters = voters * valid.to(torch.float32)
    # Ignored labels get weight 0 at a valid slot of their own superpoint (class 0), so they
    # never reach another superpoint's row of the table.
    votes = torch.zeros(size * num_classes, dtype=torch.float32, device=labels.device)
    votes.index_add_(0, index * num_classes + labels.masked_fill(ignored, 0), voters)
    table = votes.view(size, num_classes)
    # argmax returns the first maximum: ties resolve to the smallest class id.
    winner = table.argmax(dim=1)
    winner[table.sum(dim=1) == 0] = ignore_index
    return winner[index]


def self_distillation_loss(
    features_3d: torch.Tensor,
    text_embeddings: torch.Tensor,
    targets: torch.Tensor,
    temperature: float = 0.01,
    ignore_index: int = -100,
    *,
    check_finite: bool = False,
) -> torch.Tensor:
    """L_sd: cross-entropy of the point–text cosine logits / τ against pseudo-labels (Eq. 5).

    Args:
        features_3d: (N, C) float online student features.
        text_embeddings: (K, C) float prompt embeddings.
        targets: (N,) integer class per point in 0..K-1 (``ignore_index`` = no target).
        temperature: τ, finite > 0 (the paper: 0.01).
        ignore_index: target value that contributes nothing.
        check_finite: refuse NaN/inf inputs (a device sync; see the module doc).

    Raises:
        ValueError / TypeError: shapes, dtypes, targets out of range, or a temperature that is
            not finite and > 0.
    """
    temperature = _temperature(temperature)
    features_3d = _features("features_3d", features_3d, check_finite=check_finite)
    n, c = features_3d.shape
    text_embeddings = _features(
        "text_embeddings", text_embeddings, channels=c, check_finite=check_finite
    )
    k = text_embeddings.shape[0]
    targets = _vector("targets", targets, n, "int").long()
    ignored = targets == ignore_index
    out_of_range = ((targets < 0) | (targets >= k)) & ~ignored
    if bool(out_of_range.any()):
        bad = int(torch.nonzero(out_of_range)[0, 0])
        raise ValueError(
            f"targets must be in 0..{k - 1} or ignore_index {ignore_index}, got "
            f"{int(targets[bad])} at point {bad}"
        )
    if bool(ignored.all()):
        return features_3d.sum() * 0.0
    logits = text_logits(features_3d, text_embeddings, temperature)
    return F.cross_entropy(logits, targets, ignore_index=ignore_index)
