"""Builders: a :class:`ggsd.config.Config` into objects.

The model, the scene sources, the text encoder and the class embeddings. Training, evaluation
and inference all build through here, so a checkpoint's config rebuilds exactly the model it
was trained with.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from ggsd.config import Config, TextConfig
from ggsd.data.labels import LabelSet, get_label_set
from ggsd.data.openscene import OpenSceneDataset
from ggsd.data.scene import Scene
from ggsd.errors import ConfigError
from ggsd.loader.batch import input_channels
from ggsd.nn import MinkUNet, build_backbone
from ggsd.text import (
    ClipTextEncoder,
    EmbeddingCache,
    EmbeddingFile,
    MiniLMTextEncoder,
    TextEncoder,
    encode_names,
)

#: CLIP names as the papers write them → open_clip architectures of OpenAI's weights.
CLIP_ARCHITECTURES = {
    "ViT-B/32": "ViT-B-32-quickgelu",
    "ViT-L/14@336": "ViT-L-14-336-quickgelu",
    "ViT-L/14@336px": "ViT-L-14-336-quickgelu",
}


def build_model(config: Config) -> MinkUNet:
    """The student network of ``config`` (input width from ``data.input_features``)."""
    return build_backbone(
        config.model.backbone,
        in_channels=input_channels(config.data.input_features),
        out_channels=config.model.out_channels,
    )


def build_text_encoder(text: TextConfig, device: str = "cpu") -> TextEncoder:
    """The text encoder of ``text`` (never downloads: CLIP weights must be a local file)."""
    if text.encoder == "minilm":
        return MiniLMTextEncoder(device=device)
    if text.encoder == "file":
        if not text.weights:
            raise ConfigError('text.encoder = "file" needs text.weights = <embeddings file>')
        return EmbeddingFile(text.weights)
    if not text.weights:
        raise ConfigError(
            "text.encoder = clip needs text.weights = a local CLIP checkpoint "
            "(e.g. ViT-B-32.pt); ggsd never downloads weights"
        )
    arch = CLIP_ARCHITECTURES.get(text.model, text.model)
    return ClipTextEncoder(text.weights, arch, device=device)


class _Capped:
    """The first ``limit`` scenes of a source."""

    def __init__(self, source: OpenSceneDataset, limit: int) -> None:
        self.source = source
        self.limit = min(limit, len(source))

    def __len__(self) -> int:
        return self.limit

    @property
    def names(self) -> list[str]:
        return self.source.names[: self.limit]

    def load(self, index: int, rng: Optional[np.random.Generator] = None) -> Scene:
        if not 0 <= index < self.limit:
            raise IndexError(f"scene index {index} out of range for {self.limit} scenes")
        return self.source.load(index, rng)


def build_source(
    config: Config, split: str, *, teacher: bool = True, superpoints: bool = True
) -> OpenSceneDataset:
    """The scenes of ``split`` in the OpenScene layout under ``data.root``."""
    source = OpenSceneDataset(
        config.data.root,
        config.data.dataset,
        split,
        config.data.teacher if teacher else None,
        superpoints=superpoints,
    )
    if config.data.max_scenes > 0:
        return _Capped(source, config.data.max_scenes)  # type: ignore[return-value]
    return source


def label_set(config: Config) -> LabelSet:
    """The benchmark label set of ``data.label_set``."""
    return get_label_set(config.data.label_set)


def label_texts(config: Config) -> tuple[str, ...]:
    """The names a run embeds for its label set: the P prompt names (P >= K classes).

    Training (the stage-2 pseudo-labels and ``L_sd``), evaluation and the demo's predictions all
    embed these, so a model is scored against the texts it was trained with (OpenScene and the
    paper evaluate over the prompt names, e.g. ScanNet20's "other" for class "otherfurniture",
    nuScenes' 43 names for 16 classes); ``LabelSet.prompt_to_class`` maps a prompt index to its
    class.
    """
    return label_set(config).prompt_names


def class_embeddings(
    config: Config,
    names: Sequence[str],
    *,
    encoder: Optional[TextEncoder] = None,
    cache_dir: Optional[Path] = None,
) -> torch.Tensor:
    """(K, C) unit-norm embeddings of ``names`` with the configured template.

    Raises:
        ConfigError: the embedding width differs from ``model.out_channels``.
    """
    encoder = encoder or build_text_encoder(config.text)
    cache = EmbeddingCache(cache_dir) if cache_dir is not None else None
    emb = encode_names(encoder, list(names), config.text.template, cache=cache)
    if emb.shape[1] != config.model.out_channels:
        raise ConfigError(
            f"text embeddings are {emb.shape[1]}-d but model.out_channels = "
            f"{config.model.out_channels}; they must match (LSeg/CLIP B/32 512, OpenSeg 768, "
            "MiniLM 384)"
        )
    return emb
