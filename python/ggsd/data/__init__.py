"""Datasets: label sets, the Scene record and dataset readers.

Submodules: :mod:`ggsd.data.labels`, :mod:`ggsd.data.scene`, :mod:`ggsd.data.openscene`,
:mod:`ggsd.data.scannet`. The SYNTHETIC scenes are in :mod:`ggsd.synthetic`.
"""

from ggsd.data.labels import PROMPT_TEMPLATE, LabelSet, get_label_set
from ggsd.data.openscene import (
    OpenSceneDataset,
    read_fused_features,
    read_scene_3d,
    read_superpoints,
    safe_load,
    write_fused_features,
    write_scene_3d,
    write_superpoints,
)
from ggsd.data.scene import Scene

__all__ = [
    "PROMPT_TEMPLATE",
    "LabelSet",
    "OpenSceneDataset",
    "Scene",
    "get_label_set",
    "read_fused_features",
    "read_scene_3d",
    "read_superpoints",
    "safe_load",
    "write_fused_features",
    "write_scene_3d",
    "write_superpoints",
]
