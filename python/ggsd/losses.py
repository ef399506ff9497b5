"""The GGSD losses (paper §3.3–3.4), as pure functions on per-point tensors.

Shapes: N points of a batch (all scenes concatenated), C feature channels, S superpoints (ids made
unique across the batch), K text classes. Features need not be normalised: every loss compares
directions (cosine), as OpenScene does.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F


def pixel_point_loss(
    features_3d: torch.Tensor, features_2d: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """L_p = 1 − cos(F2D, F3D), averaged over the points that have a fused 2D feature.

    Args:
        features_3d: (N, C) student features of every point.
        features_2d: (M, C) fused teacher features of the points where ``mask`` is true, in
            ascending point order (the OpenScene file layout).
        mask: (N,) bool, which points have a 2D feature (M of them).

    Returns:
        Scalar loss; 0 when no point has a feature (so a batch without views contributes nothing).
    """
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
) -> torch.Tensor:
    """L_sp = 1 − cos(mean_sp F2D, mean_sp F3D) (paper Eq. 2–3).

    The 2D mean of a superpoint runs over its points that have a fused feature, the 3D mean over
    all its points; the loss averages over superpoints with at least one 2D feature.

    Args:
        features_3d: (N, C) student features.
        features_2d: (M, C) fused teacher features of the masked points.
        mask: (N,) bool.
        superpoint_ids: (N,) int64 in 0..S-1, unique across the scenes of the batch.
    """
    size = int(superpoint_ids.max().item()) + 1 if superpoint_ids.numel() else 0
    mean_3d, _ = scatter_mean(features_3d, superpoint_ids, size)
    mean_2d, count_2d = scatter_mean(features_2d.to(features_3d.dtype), superpoint_ids[mask], size)
    seen = count_2d > 0
    if not bool(seen.any()):
        return features_3d.sum() * 0.0
    cos = F.cosine_similarity(mean_3d[seen], mean_2d[seen], dim=1)
    return (1.0 - cos).mean()


def text_logits(
    features: torch.Tensor, text_embeddings: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """(N, K) cosine similarities between point features and text embeddings, / temperature."""
    f = F.normalize(features.float(), dim=1)
    t = F.normalize(text_embeddings.float().to(f.device), dim=1)
    return f @ t.T / temperature


def pseudo_labels(features: torch.Tensor, text_embeddings: torch.Tensor) -> torch.Tensor:
    """(N,) int64 argmax over classes of the point–text similarity (paper Eq. 4)."""
    return text_logits(features, text_embeddings).argmax(dim=1)


def superpoint_vote(
    labels: torch.Tensor,
    superpoint_ids: torch.Tensor,
    num_classes: int,
    valid: Optional[torch.Tensor] = None,
    ignore_index: int = -100,
) -> torch.Tensor:
    """Replaces every point's label by the majority label of its superpoint (paper §3.4).

    Args:
        labels: (N,) int64 in 0..num_classes-1.
        superpoint_ids: (N,) int64 in 0..S-1.
        num_classes: K.
        valid: optional (N,) bool; only valid points vote (all points receive the result).
        ignore_index: the label of points whose superpoint has no valid voter.

    Returns:
        (N,) int64 voted labels. Ties go to the smallest class id (deterministic).
    """
    if labels.numel() == 0:
        return labels.clone()
    size = int(superpoint_ids.max().item()) + 1
    voters = torch.ones_like(labels, dtype=torch.float32)
    if valid is not None:
        voters = voters * valid.to(torch.float32)
    votes = torch.zeros(size * num_classes, dtype=torch.float32, device=labels.device)
    votes.index_add_(0, superpoint_ids * num_classes + labels, voters)
    table = votes.view(size, num_classes)
    # argmax returns the first maximum: ties resolve to the smallest class id.
    winner = table.argmax(dim=1)
    winner[table.sum(dim=1) == 0] = ignore_index
    return winner[superpoint_ids]


def self_distillation_loss(
    features_3d: torch.Tensor,
    text_embeddings: torch.Tensor,
    targets: torch.Tensor,
    temperature: float = 0.01,
    ignore_index: int = -100,
) -> torch.Tensor:
    """L_sd: cross-entropy of the point–text cosine logits / τ against pseudo-labels (Eq. 5).

    Args:
        features_3d: (N, C) online student features.
        text_embeddings: (K, C) prompt embeddings.
        targets: (N,) int64 class per point (``ignore_index`` = no target).
        temperature: τ (the paper: 0.01).
        ignore_index: target value that contributes nothing.
    """
    if not bool((targets != ignore_index).any()):
        return features_3d.sum() * 0.0
    logits = text_logits(features_3d, text_embeddings, temperature)
    return F.cross_entropy(logits, targets, ignore_index=ignore_index)
