"""``ggsd prepare``: the per-scene caches training reads (superpoints, fused 2D features).

For every scene of an OpenScene-layout dataset (or a user's own scans), computes

* superpoints: VCCS (:func:`ggsd.geom.supervoxels`, indoors) or the supplement's outdoor recipe
  (:func:`ggsd.geom.outdoor_superpoints`, LiDAR), written with
  :func:`ggsd.data.openscene.write_superpoints` to ``<output>/<dataset>_superpoints/<scene>.pt``
  together with the parameters;
* given RGB-D frames and a 2D teacher, fused features (:func:`ggsd.fusion.fuse_scene`) written
  with :func:`ggsd.data.openscene.write_fused_features` to
  ``<output>/<dataset>_multiview_<teacher>/<scene>_<k>.pt``, with the fusion settings of a
  per-dataset preset (:data:`FUSION_PRESETS`: ScanNet, Matterport, nuScenes; single fields
  overridden by keyword or CLI flag) recorded in ``<scene>.fusion.json`` beside them.

Every file is written atomically; a scene whose outputs exist and are readable is skipped, so a
killed run resumes where it stopped; a resumed run whose settings differ from the recorded ones
refuses with a message (see :mod:`ggsd.prepare.run`). Scenes run in parallel worker processes
(spawned, each with ``GGSD_NUM_THREADS=1`` so the Rust pools do not oversubscribe the cores),
and ``shard=(i, n)`` lets ``n`` machines split a dataset: of the scenes sorted by (name,
split), shard ``i`` takes every ``n``-th one starting at ``i``.

Frames of scene ``<scene>`` are read from ``<frames>/<scene>/`` (ScanNet's / OpenScene's 2D
layout: ``color/``, ``depth/``, ``pose/``, optional ``intrinsic/intrinsic_depth.txt``; see
:func:`ggsd.data.scannet.iter_frames`).

Modules: :mod:`ggsd.prepare.options` (frozen options, fusion presets, shards),
:mod:`ggsd.prepare.tasks` (the scenes and the work on one scene), :mod:`ggsd.prepare.run` (the
resumable loop, workers, progress, and the entry points re-exported here).
"""

from ggsd.prepare.options import (
    FUSION_PRESETS,
    PRESET_KEYS,
    ExtractorSpec,
    FusionOptions,
    FusionPreset,
    SuperpointOptions,
    parse_shard,
    preset_for_dataset,
    resolve_preset,
)
from ggsd.prepare.run import (
    PrepareSummary,
    prepare_dataset,
    prepare_scans,
    prepare_scene,
    remove_stale_temporaries,
)
from ggsd.prepare.tasks import (
    SCAN_SUFFIXES,
    SceneResult,
    SceneTask,
    dataset_tasks,
    scan_tasks,
    shard_tasks,
)

__all__ = [
    "FUSION_PRESETS",
    "PRESET_KEYS",
    "SCAN_SUFFIXES",
    "ExtractorSpec",
    "FusionOptions",
    "FusionPreset",
    "PrepareSummary",
    "SceneResult",
    "SceneTask",
    "SuperpointOptions",
    "dataset_tasks",
    "parse_shard",
    "prepare_dataset",
    "prepare_scans",
    "prepare_scene",
    "preset_for_dataset",
    "remove_stale_temporaries",
    "resolve_preset",
    "scan_tasks",
    "shard_tasks",
]
