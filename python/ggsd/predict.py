"""Inference: open-vocabulary segmentation and text queries with a trained checkpoint.

    seg = Segmenter.from_checkpoint("runs/scannet/checkpoints/last.pt")
    result = seg.segment(points, ["chair", "table", "lamp"], colors=colors)
    heat = seg.query(points, "a red chair", colors=colors)

The network's point features are compared with text embeddings by cosine similarity (paper §3.5).
The text encoder is the one the checkpoint's config names (CLIP with local weights, MiniLM, or an
embeddings file); pass ``encoder=`` to use another of the same width.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from ggsd._validate import float_array, positive_int
from ggsd.builders import build_text_encoder
from ggsd.config import Config
from ggsd.data.scene import Scene
from ggsd.errors import ConfigError
from ggsd.eval.evaluate import point_logits_3d
from ggsd.loader.batch import collate
from ggsd.losses import text_logits
from ggsd.render import palette, render_heatmap_png, render_labels_png, write_ply
from ggsd.text import TextEncoder, encode_names
from ggsd.train.checkpoint import load_model


@dataclass(frozen=True)
class Segmentation:
    """Per-point result of :meth:`Segmenter.segment`.

    Attributes:
        labels: (N,) int64 index into ``names``.
        scores: (N,) float32 cosine similarity of the chosen name.
        names: the K vocabulary words.
    """

    labels: np.ndarray
    scores: np.ndarray
    names: tuple[str, ...]


class Segmenter:
    """A trained GGSD network plus a text encoder."""

    def __init__(
        self,
        model: nn.Module,
        config: Config,
        *,
        encoder: Optional[TextEncoder] = None,
        template: Optional[str] = None,
    ) -> None:
        self.model = model.eval()
        self.config = config
        self._encoder = encoder
        self.template = config.text.template if template is None else template

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint: Union[str, Path],
        *,
        device: Union[str, torch.device] = "cpu",
        weights: str = "model",
        encoder: Optional[TextEncoder] = None,
        template: Optional[str] = None,
    ) -> Segmenter:
        """Loads a checkpoint written by ``ggsd train``."""
        model, config = load_model(checkpoint, device=device, weights=weights)
        return cls(model, config, encoder=encoder, template=template)

    @property
    def device(self) -> torch.device:
        """Where the network runs."""
        return next(self.model.parameters()).device

    @property
    def encoder(self) -> TextEncoder:
        """The text encoder (built on first use from the checkpoint's config)."""
        if self._encoder is None:
            self._encoder = build_text_encoder(self.config.text)
        return self._encoder

    def embed(self, names: Sequence[str]) -> torch.Tensor:
        """(K, C) unit-norm embeddings of ``names`` formatted with the prompt template."""
        emb = encode_names(self.encoder, list(names), self.template)
        if emb.shape[1] != self.config.model.out_channels:
            raise ConfigError(
                f"the text encoder gives {emb.shape[1]}-d embeddings but the model outputs "
                f"{self.config.model.out_channels}-d features"
            )
        return emb.to(self.device)

    def _scene(self, points: Any, colors: Optional[Any]) -> Scene:
        pts = float_array("points", points, (None, 3))
        if pts.shape[0] == 0:
            raise ValueError("points is empty")
        cols = None if colors is None else float_array("colors", colors, (pts.shape[0], 3))
        if cols is not None and cols.max() > 1.0:
            cols = cols / 255.0  # uint8-range colours
        if self.config.data.input_features == "color" and cols is None:
            raise ValueError("this model takes colours as input: pass colors=(N, 3)")
        return Scene(pts, cols)

    @torch.no_grad()
    def features(self, points: Any, colors: Optional[Any] = None) -> torch.Tensor:
        """(N, C) float32 per-point features of the network."""
        batch = collate(
            [self._scene(points, colors)],
            voxel_size=self.config.data.voxel_size,
            input_kind=self.config.data.input_features,
            require_features=False,
        ).to(self.device)
        return self.model(batch.input).to_points().float()

    @torch.no_grad()
    def segment(
        self,
        points: Any,
        names: Sequence[str],
        colors: Optional[Any] = None,
        *,
        tta: int = 1,
    ) -> Segmentation:
        """Labels every point with the most similar of ``names``.

        Args:
            points: (N, 3) float, metres.
            names: the vocabulary (any words).
            colors: (N, 3) in [0, 1] (or 0–255), needed when the model takes colour input.
            tta: >1 sums the logits of that many randomly rotated/scaled passes.
        """
        if not names:
            raise ValueError("names must not be empty")
        tta = positive_int("tta", tta)
        text = self.embed(names)
        logits = point_logits_3d(
            self.model, self._scene(points, colors), text, self.config, tta=tta
        )
        scores, labels = (logits / max(1, tta)).max(dim=1)
        return Segmentation(labels.cpu().numpy(), scores.cpu().numpy(), tuple(names))

    @torch.no_grad()
    def query(self, points: Any, text: str, colors: Optional[Any] = None) -> np.ndarray:
        """(N,) float32 cosine similarity of every point to ``text``."""
        if not text.strip():
            raise ValueError("text must not be empty")
        # Free-form queries are used verbatim (no template): "a red chair" is already a phrase.
        emb = encode_names(self.encoder, [text], "{}").to(self.device)
        if emb.shape[1] != self.config.model.out_channels:
            raise ConfigError("text embedding width does not match the model")
        return text_logits(self.features(points, colors), emb)[:, 0].cpu().numpy()


def save_segmentation(
    output_stem: Union[str, Path], points: np.ndarray, result: Segmentation
) -> tuple[Path, Path, Path]:
    """Writes the PLY, PNG and label files of a segmentation.

    ``<stem>.ply`` (coloured, with label and score properties), ``<stem>.png`` (with a legend)
    and ``<stem>_labels.npy``; returns the three paths.
    """
    from ggsd.io import atomic_save

    stem = Path(output_stem)
    colors = palette(len(result.names))
    ply = write_ply(
        stem.with_suffix(".ply"),
        points,
        colors[result.labels],
        scalars={"label": result.labels.astype(np.int32), "score": result.scores},
    )
    png = render_labels_png(stem.with_suffix(".png"), points, result.labels, result.names, colors)
    npy = stem.parent / f"{stem.name}_labels.npy"
    atomic_save(npy, lambda handle: np.save(handle, result.labels))
    return ply, png, npy


def save_heatmap(
    output_stem: Union[str, Path], points: np.ndarray, scores: np.ndarray, text: str
) -> tuple[Path, Path]:
    """Writes ``<stem>.ply`` (viridis colours + score) and ``<stem>.png`` (with a colour bar)."""
    from ggsd.render import colormap

    stem = Path(output_stem)
    low, high = float(scores.min()), float(scores.max())
    norm = (scores - low) / (high - low) if high > low else np.zeros_like(scores)
    ply = write_ply(stem.with_suffix(".ply"), points, colormap(norm), scalars={"score": scores})
    png = render_heatmap_png(stem.with_suffix(".png"), points, scores, title=text)
    return ply, png
