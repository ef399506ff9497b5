"""Label sets against the GGSD supplement and the benchmark definitions."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from ggsd.data import labels as L
from ggsd.errors import ConfigError

# The supplement's text, copied verbatim (ggsd_paper.tex, "Dataset Partitioning ... NYU-40").
SUPPLEMENT_HEAD = (
    "wall, floor, cabinet, bed, chair, bathtub, table, door, toilet, bookshelf, curtain, "
    "and ceiling"
)
SUPPLEMENT_COMMON = (
    "sofa, counter, desk, dresser, refrigerator, shelves, shower curtain, night stand, window, "
    "picture, sink and floor mat"
)
SUPPLEMENT_TAIL = (
    "blinds, mirror, clothes, pillow, book, box, whiteboard, lamp, towel, bag, person, "
    "and television"
)


def _split(text: str) -> list[str]:
    return [w.strip() for w in re.split(r",\s*(?:and\s+)?|\s+and\s+", text) if w.strip()]


def _paper() -> Path:
    for base in Path(__file__).resolve().parents:
        candidate = base / "shared" / "paper" / "ggsd_paper.tex"
        if candidate.is_file():
            return candidate
    pytest.skip("the paper (shared/paper/ggsd_paper.tex) is not beside this checkout")


def test_nyu40_groups_match_supplement() -> None:
    names = L.NYU40.prompt_names  # the supplement writes "book" for NYU40's "books"
    for group, text in (
        ("head", SUPPLEMENT_HEAD),
        ("common", SUPPLEMENT_COMMON),
        ("tail", SUPPLEMENT_TAIL),
    ):
        got = [names[i] for i in L.NYU40.group(group)]
        assert sorted(got) == sorted(_split(text)), group
        assert len(got) == 12
    every = [i for g in ("head", "common", "tail") for i in L.NYU40.group(g)]
    assert len(set(every)) == 36
    left_out = {L.NYU40.class_names[i] for i in set(range(40)) - set(every)}
    assert left_out == {"otherstructure", "otherfurniture", "otherprop", "paper"}


def test_nyu40_groups_match_paper_tex() -> None:
    tex = _paper().read_text()
    for group, key in (("head", "Head"), ("common", "Common"), ("tail", "Tail")):
        m = re.search(r"\\textit\{" + key + r"\} classes contain (.*?)\.", tex)
        assert m, key
        got = sorted(L.NYU40.prompt_names[i] for i in L.NYU40.group(group))
        assert got == sorted(_split(m.group(1)))


def test_nuscenes_43_prompts_match_paper_table() -> None:
    assert L.NUSCENES16.num_classes == 16 and L.NUSCENES16.num_prompts == 43
    tex = _paper().read_text()
    table = tex[
        tex.index("nuScenes 16 labels & Our pre-defined labels") : tex.index(
            r"\bottomrule", tex.index("nuScenes 16 labels")
        )
    ]
    rows = {}
    for line in table.split("\\\\"):
        if "&" not in line or "pre-defined" in line:
            continue
        cls, prompts = line.split("&")
        cls = cls.replace(r"\midrule", "").strip()
        prompts = re.sub(r"\\parbox\[t\]\{4cm\}\{(.*)\}", r"\1", prompts.strip())
        rows[cls] = [p.strip() for p in prompts.split(",")]
    assert len(rows) == 16
    for k, cls in enumerate(L.NUSCENES16.class_names):
        mine = [
            p for p, c in zip(L.NUSCENES16.prompt_names, L.NUSCENES16.prompt_to_class) if c == k
        ]
        assert mine == rows[cls], cls


def test_nuscenes_prompt_mapping_matches_openscene_indices() -> None:
    # OpenScene's MAPPING_NUSCENES_DETAILS, reordered to the supplement's pedestrian/person order.
    expected = (
        0,
        0,
        1,
        2,
        3,
        4,
        4,
        4,
        4,
        4,
        5,
        6,
        6,
        7,
        8,
        8,
        8,
        8,
        8,
        9,
        10,
        11,
        11,
        11,
        12,
        13,
        13,
        13,
        13,
        13,
        13,
        14,
        14,
        14,
        14,
        15,
        15,
        15,
        15,
        15,
        15,
        15,
        15,
    )
    assert L.NUSCENES16.prompt_to_class == expected


def test_scannet20_and_nyu40_mapping() -> None:
    assert L.SCANNET20.num_classes == 20
    assert L.SCANNET20_NYU40_IDS == (
        1,
        2,
        3,
        4,
        5,
        6,
        7,
        8,
        9,
        10,
        11,
        12,
        14,
        16,
        24,
        28,
        33,
        34,
        36,
        39,
    )
    ids = np.arange(0, 42)
    got = L.nyu40_to_scannet20(ids)
    # Reference: OpenScene's remapper, written independently.
    ref = np.full(150, 255)
    for i, x in enumerate(L.SCANNET20_NYU40_IDS):
        ref[x] = i
    np.testing.assert_array_equal(got, ref[ids])
    for nyu, name in ((1, "wall"), (14, "desk"), (24, "refrigerator"), (39, "otherfurniture")):
        assert L.SCANNET20.class_names[got[nyu]] == name
        assert L.NYU40.class_names[nyu - 1] == name
    assert L.SCANNET20.prompt_names[-1] == "other"
    np.testing.assert_array_equal(
        L.nyu40_to_index(np.array([0, 1, 40, 41, -1])), [255, 0, 39, 255, 255]
    )


def test_scannet200_and_matterport() -> None:
    assert L.SCANNET200.num_classes == 200 and len(L.SCANNET200_IDS) == 200
    assert L.SCANNET200.remap_dataset_ids(np.array([1, 2, 1191, 12, 5000]))[:3].tolist() == [
        0,
        1,
        199,
    ]
    assert L.SCANNET200.remap_dataset_ids(np.array([12]))[0] == 255
    assert L.MATTERPORT21.num_classes == 21 and L.MATTERPORT21.class_names[-2:] == (
        "other",
        "ceiling",
    )
    for k in (40, 80, 160):
        s = L.get_label_set(f"matterport{k}")
        assert s.num_classes == k
        assert s.class_names == L.MATTERPORT160.class_names[:k]
    assert L.MATTERPORT40.class_names[-1] == "faucet" and L.MATTERPORT80.class_names[-1] == "bucket"


def test_prompt_mapping_and_scores() -> None:
    s = L.NUSCENES16
    assert s.prompts()[0] == "a barrier in a scene"
    assert L.PROMPT_TEMPLATE == "a {} in a scene"
    pred = np.array([0, 1, 12, 42, 255])
    np.testing.assert_array_equal(s.prompt_to_class_labels(pred), [0, 0, 6, 15, 255])
    with pytest.raises(ConfigError, match="prompt_predictions"):
        s.prompt_to_class_labels(np.array([43]))
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(50, 43))
    cls = s.class_scores(scores)
    assert cls.shape == (50, 16)
    np.testing.assert_array_equal(cls.argmax(1), s.prompt_to_class_labels(scores.argmax(1)))
    t = s.class_scores(torch.from_numpy(scores))
    np.testing.assert_allclose(t.numpy(), cls)


def test_registry_and_errors() -> None:
    assert set(L.LABEL_SETS) == {
        "scannet20",
        "scannet200",
        "nyu40",
        "matterport21",
        "matterport40",
        "matterport80",
        "matterport160",
        "nuscenes16",
    }
    for s in L.LABEL_SETS.values():
        assert s.ignore_index == 255 and len(set(s.class_names)) == s.num_classes
    with pytest.raises(ConfigError, match="valid: matterport160"):
        L.get_label_set("nope")
    with pytest.raises(ConfigError, match="not a class"):
        L.SCANNET20.class_index("ceiling")
    with pytest.raises(ConfigError, match="groups: head"):
        L.NYU40.group("rare")
    with pytest.raises(ConfigError, match="every class"):
        L.LabelSet("bad", ("a", "b"), ("a",), (0,))
