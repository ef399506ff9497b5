"""``ggsd eval``: open-vocabulary segmentation scores of a trained model (or of the 2D teacher).

Modes (``eval.mode``):

* ``distill`` — the 3D network alone, the paper's setting (and the default);
* ``fusion`` — the fused 2D teacher features themselves ("2D Fusion Projection" in the paper's
  tables); only points that some view sees have a prediction. As in OpenScene's evaluation
  (``mark_no_feature_to_unknown``) the unseen points count as wrong (``eval.unseen = "miss"``,
  the default, comparable with the 3D rows, which predict every point); ``"skip"`` scores the
  seen points only. The coverage is reported either way;
* ``ensemble`` — OpenScene's 2D-3D ensemble: per point, the 2D or the 3D prediction, whichever has
  the higher similarity score (3D where no view sees the point).

Predictions are made over the label set's prompt names (e.g. nuScenes' 43) and mapped back to the
benchmark classes. Evaluation is deterministic unless ``eval.tta`` > 1, which sums the logits of
that many randomly rotated/scaled passes (OpenScene's test-time augmentation).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ggsd._validate import positive_int
from ggsd.builders import build_source, class_embeddings, label_set, label_texts
from ggsd.config import Config
from ggsd.data.labels import LabelSet
from ggsd.data.scene import Scene
from ggsd.eval.metrics import ConfusionMatrix, SegmentationScores
from ggsd.io import atomic_write_text
from ggsd.loader.batch import collate
from ggsd.loader.transforms import Compose, RandomRotateZ, RandomScale
from ggsd.losses import text_logits
from ggsd.text import TextEncoder


@dataclass(frozen=True)
class EvalReport:
    """Scores of one evaluation run, with what was evaluated."""

    scores: SegmentationScores
    mode: str
    split: str
    num_scenes: int
    coverage: float  # share of labelled points that received a prediction
    groups: dict[str, tuple[float, float]]  # group name → (mIoU, mAcc)
    unseen: str = "miss"  # fusion mode: unseen points counted as wrong ("miss") or "skip"ped

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "mode": self.mode,
            "split": self.split,
            "num_scenes": self.num_scenes,
            "coverage": self.coverage,
            "unseen": self.unseen,
            "groups": {k: {"miou": v[0], "macc": v[1]} for k, v in self.groups.items()},
            **self.scores.to_dict(),
        }

    def table(self) -> str:
        """A console table: per-class IoU/Acc, then the means."""
        s = self.scores
        lines = [f"{'class':<24} {'IoU':>7} {'Acc':>7}"]
        for name, iou, acc, present in zip(s.class_names, s.iou, s.accuracy, s.present):
            if present:
                lines.append(f"{name:<24} {100 * iou:7.1f} {100 * acc:7.1f}")
            else:
                lines.append(f"{name:<24} {'—':>7} {'—':>7}  (absent)")
        lines.append(f"{'mean (present classes)':<24} {100 * s.miou:7.1f} {100 * s.macc:7.1f}")
        lines.append(
            f"{'mean (all K, OpenScene)':<24} {100 * s.miou_all:7.1f} {100 * s.macc_all:7.1f}"
        )
        for group, (miou, macc) in self.groups.items():
            lines.append(f"{group:<24} {100 * miou:7.1f} {100 * macc:7.1f}")
        lines.append(
            f"{self.mode} on {self.split}: {self.num_scenes} scenes, {s.num_points:,} labelled "
            f"points, coverage {100 * self.coverage:.1f}%"
            + (
                f" (unseen points {'count as wrong' if self.unseen == 'miss' else 'skipped'})"
                if self.coverage < 1.0
                else ""
            )
        )
        return "\n".join(lines)

    def write(self, output_dir: Union[str, Path], stem: str = "eval") -> tuple[Path, Path]:
        """Writes ``<stem>.json`` and ``<stem>.csv`` (per-class) atomically."""
        out = Path(output_dir)
        json_path, csv_path = out / f"{stem}.json", out / f"{stem}.csv"
        atomic_write_text(json_path, json.dumps(self.to_dict(), indent=2))
        buffer = io.StringIO()
        writer = csv.writer(buffer)
        writer.writerow(["class", "iou", "accuracy", "present"])
        s = self.scores
        for row in zip(s.class_names, s.iou, s.accuracy, s.present):
            writer.writerow([row[0], f"{row[1]:.6f}", f"{row[2]:.6f}", int(row[3])])
        atomic_write_text(csv_path, buffer.getvalue())
        return json_path, csv_path


@torch.no_grad()
def point_logits_3d(
    model: nn.Module,
    scene: Scene,
    prompts: torch.Tensor,
    config: Config,
    *,
    tta: int = 1,
    seed: int = 0,
) -> torch.Tensor:
    """(N, P) cosine logits of the 3D network for every point, summed over ``tta`` >= 1 passes."""
    tta = positive_int("tta", tta)
    device = next(model.parameters()).device
    augment = Compose((RandomRotateZ(), RandomScale(0.9, 1.1)))
    rng = np.random.default_rng(seed)
    total: Optional[torch.Tensor] = None
    for i in range(max(1, tta)):
        view = scene if i == 0 and tta <= 1 else augment(scene, rng)
        batch = collate(
            [view],
            voxel_size=config.data.voxel_size,
            input_kind=config.data.input_features,
            require_features=False,
        ).to(device)
        features = model(batch.input).to_points().float()
        logits = text_logits(features, prompts)
        total = logits if total is None else total + logits
    assert total is not None
    return total


def predict_scene(
    model: Optional[nn.Module],
    scene: Scene,
    prompts: torch.Tensor,
    labels: LabelSet,
    config: Config,
    mode: str,
    *,
    tta: int = 1,
) -> np.ndarray:
    """(N,) predicted class per point (−1 = no prediction, only in ``fusion`` mode)."""
    prompt_to_class = torch.as_tensor(labels.prompt_to_class, dtype=torch.long)
    n = scene.num_points
    if mode in ("fusion", "ensemble"):
        if scene.features is None or scene.feature_mask is None:
            raise ValueError(f"scene {scene.name} has no fused features for {mode} mode")
        mask = torch.from_numpy(np.asarray(scene.feature_mask, bool))
        logits_2d = text_logits(
            torch.from_numpy(np.asarray(scene.features, np.float32)), prompts.cpu()
        )
        score_2d, prompt_2d = logits_2d.max(dim=1)
    if mode == "fusion":
        out = torch.full((n,), -1, dtype=torch.long)
        out[mask] = prompt_to_class[prompt_2d]
        return out.numpy()
    if model is None:
        raise ValueError(f"{mode} mode needs a model")
    logits_3d = point_logits_3d(model, scene, prompts, config, tta=tta).cpu()
    score_3d, prompt_3d = (logits_3d / max(1, tta)).max(dim=1)
    pred = prompt_to_class[prompt_3d]
    if mode == "ensemble":
        use_2d = torch.zeros(n, dtype=torch.bool)
        use_2d[mask] = score_2d > score_3d[mask]
        full_2d = torch.zeros(n, dtype=torch.long)
        full_2d[mask] = prompt_to_class[prompt_2d]
        pred = torch.where(use_2d, full_2d, pred)
    return pred.numpy()


def evaluate(
    model: Optional[nn.Module],
    config: Config,
    *,
    split: Optional[str] = None,
    mode: Optional[str] = None,
    tta: Optional[int] = None,
    unseen: Optional[str] = None,
    encoder: Optional[TextEncoder] = None,
    progress: bool = True,
    cache_dir: Optional[Path] = None,
) -> EvalReport:
    """Scores ``model`` (or the fused teacher, ``mode="fusion"``) on a split of the data."""
    mode = mode or config.eval.mode
    split = split or config.eval.split
    tta = positive_int("tta", config.eval.tta if tta is None else tta)
    unseen = unseen or config.eval.unseen
    if unseen not in ("miss", "skip"):
        raise ValueError(f"unseen must be 'miss' or 'skip', got {unseen!r}")
    labels = label_set(config)
    prompts = class_embeddings(config, label_texts(config), encoder=encoder, cache_dir=cache_dir)
    if model is not None:
        prompts = prompts.to(next(model.parameters()).device)
        model.eval()
    source = build_source(config, split, teacher=mode != "distill", superpoints=False)
    matrix = ConfusionMatrix(labels.class_names, ignore_index=labels.ignore_index)
    labelled = covered = 0
    for index in tqdm(range(len(source)), desc=f"eval {mode}", disable=not progress, leave=False):
        scene = source.load(index)
        if scene.labels is None:
            raise ValueError(f"scene {scene.name} has no labels to evaluate against")
        pred = predict_scene(model, scene, prompts, labels, config, mode, tta=tta)
        gt = np.asarray(scene.labels, np.int64)
        keep = (pred >= 0) & (gt != labels.ignore_index)
        labelled += int((gt != labels.ignore_index).sum())
        covered += int(keep.sum())
        matrix.update(pred[keep], gt[keep])
        if unseen == "miss":
            matrix.update_missed(gt[pred < 0])
    scores = matrix.scores()
    groups = {
        name: scores.subset([labels.class_names[i] for i in members])
        for name, members in labels.groups
    }
    return EvalReport(
        scores=scores,
        mode=mode,
        split=split,
        num_scenes=len(source),
        coverage=covered / labelled if labelled else float("nan"),
        groups=groups,
        unseen=unseen,
    )
