"""Benchmark label sets, their text prompts, and the mapping from prompt names back to classes.

Every label set is a frozen :class:`LabelSet`. Class *indices* (0..K-1, ignore 255) are what the
OpenScene ``.pth`` files store and what metrics count; *prompt names* are the words sent to a text
encoder (through :data:`PROMPT_TEMPLATE`); ``prompt_to_class`` maps each prompt back to its class,
so that a prediction over prompts (argmax over P prompt embeddings) becomes a benchmark class.

Sources:

* ScanNet20 / ScanNet200: the ScanNet benchmark's ``VALID_CLASS_IDS_20`` (NYU40 ids) and
  ``VALID_CLASS_IDS_200`` (ScanNet raw category ids) with their class names.
* NYU40: the 40 NYU-Depth-v2 classes of ScanNet's ``.labels.ply`` files, with the Head / Common /
  Tail split of the GGSD paper's supplement (36 classes; ``otherstructure``, ``otherfurniture``,
  ``otherprop`` are excluded there, and ``paper`` is in none of the three lists of the supplement).
* Matterport21 and the K = 40 / 80 / 160 most common NYU classes of Matterport3D (the names as
  OpenScene's evaluation uses them, including the dataset's spellings ``refridgerator`` and
  ``excercise equipment``).
* nuScenes16 with the supplement's 43 unambiguous prompt names (Table A1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from ggsd._validate import int_array
from ggsd.errors import ConfigError

#: The prompt template of the paper (Sec. 4, "a {} in a scene").
PROMPT_TEMPLATE = "a {} in a scene"
#: The label value that means "not annotated / not evaluated" in every label set.
IGNORE_INDEX = 255


@dataclass(frozen=True)
class LabelSet:
    """A benchmark's classes, the prompt names that stand for them, and optional class groups.

    Attributes:
        name: registry name, e.g. ``"scannet20"``.
        class_names: the K benchmark class names; class index ``k`` is ``class_names[k]``.
        prompt_names: the P ≥ K names sent to a text encoder (formatted with a template).
        prompt_to_class: (P,) class index of each prompt name (a tuple; see :attr:`prompt_map`).
        ignore_index: label value of unannotated points (255).
        groups: named class groups as ``(group, class indices)`` pairs, e.g. NYU40's Head / Common /
            Tail of the GGSD supplement.
        dataset_ids: optional per-class id in the dataset's raw label space (NYU40 ids for
            ScanNet20, ScanNet category ids for ScanNet200), used by :meth:`remap_dataset_ids`.
    """

    name: str
    class_names: tuple[str, ...]
    prompt_names: tuple[str, ...]
    prompt_to_class: tuple[int, ...]
    ignore_index: int = IGNORE_INDEX
    groups: tuple[tuple[str, tuple[int, ...]], ...] = ()
    dataset_ids: Optional[tuple[int, ...]] = None

    def __post_init__(self) -> None:
        k = len(self.class_names)
        if len(set(self.class_names)) != k:
            raise ConfigError(f"label set {self.name!r}: class names are not unique")
        if len(self.prompt_names) != len(self.prompt_to_class):
            raise ConfigError(
                f"label set {self.name!r}: {len(self.prompt_names)} prompt names but "
                f"{len(self.prompt_to_class)} prompt_to_class entries"
            )
        if len(set(self.prompt_names)) != len(self.prompt_names):
            raise ConfigError(f"label set {self.name!r}: prompt names are not unique")
        if sorted(set(self.prompt_to_class)) != list(range(k)):
            raise ConfigError(
                f"label set {self.name!r}: every class needs at least one prompt and every "
                f"prompt a class in 0..{k - 1}"
            )
        for group, members in self.groups:
            if any(not 0 <= m < k for m in members):
                raise ConfigError(f"label set {self.name!r}: group {group!r} out of range")
        if self.dataset_ids is not None and len(self.dataset_ids) != k:
            raise ConfigError(f"label set {self.name!r}: dataset_ids must have {k} entries")

    @property
    def num_classes(self) -> int:
        """K, the number of benchmark classes."""
        return len(self.class_names)

    @property
    def num_prompts(self) -> int:
        """P, the number of prompt names."""
        return len(self.prompt_names)

    @property
    def prompt_map(self) -> np.ndarray:
        """(P,) int64 class index of each prompt name."""
        return np.asarray(self.prompt_to_class, dtype=np.int64)

    def prompts(self, template: str = PROMPT_TEMPLATE) -> list[str]:
        """The P prompt strings, ``template.format(name)`` for every prompt name."""
        if "{}" not in template:
            raise ConfigError(f"prompt template must contain '{{}}', got {template!r}")
        return [template.format(n) for n in self.prompt_names]

    def class_index(self, class_name: str) -> int:
        """The index of ``class_name``; :class:`ConfigError` listing the valid names otherwise."""
        try:
            return self.class_names.index(class_name)
        except ValueError:
            raise ConfigError(
                f"{class_name!r} is not a class of {self.name}; "
                f"valid: {', '.join(self.class_names)}"
            ) from None

    def group(self, group: str) -> tuple[int, ...]:
        """The class indices of group ``group`` (e.g. ``"head"``)."""
        for name, members in self.groups:
            if name == group:
                return members
        valid = ", ".join(n for n, _ in self.groups) or "none"
        raise ConfigError(f"label set {self.name} has no group {group!r}; groups: {valid}")

    def prompt_to_class_labels(self, prompt_predictions: Any) -> np.ndarray:
        """Maps predicted prompt indices to class indices.

        Args:
            prompt_predictions: (N,) integer prompt index in 0..P-1 per point; ``ignore_index``
                passes through unchanged.

        Returns:
            (N,) int64 class indices in 0..K-1 (or ``ignore_index``).
        """
        pred = int_array("prompt_predictions", prompt_predictions, (None,))
        ignore = pred == self.ignore_index
        bad = ~ignore & ((pred < 0) | (pred >= self.num_prompts))
        if bad.any():
            raise ConfigError(
                f"prompt_predictions must be in 0..{self.num_prompts - 1} (or "
                f"{self.ignore_index}), found {int(pred[bad][0])}"
            )
        out = self.prompt_map[np.where(ignore, 0, pred)]
        out[ignore] = self.ignore_index
        return out

    def class_scores(self, prompt_scores: Any) -> Any:
        """Per-class scores from per-prompt scores: the maximum over each class's prompts.

        Args:
            prompt_scores: (N, P) scores (NumPy array or torch tensor, e.g. cosine similarities).

        Returns:
            (N, K) scores of the same array type and dtype, ``max`` over the prompts of each class
            (so ``argmax`` of the result equals :meth:`prompt_to_class_labels` of the argmax).
        """
        shape = tuple(prompt_scores.shape)
        if len(shape) != 2 or shape[1] != self.num_prompts:
            raise ConfigError(f"prompt_scores must have shape (N, {self.num_prompts}), got {shape}")
        if self.num_prompts == self.num_classes and self.prompt_to_class == tuple(
            range(self.num_classes)
        ):
            return prompt_scores
        columns = []
        for k in range(self.num_classes):
            idx = [p for p, c in enumerate(self.prompt_to_class) if c == k]
            columns.append(prompt_scores[:, idx].max(1))
        if hasattr(prompt_scores, "detach"):  # torch: max returns (values, indices)
            import torch

            return torch.stack([c.values for c in columns], 1)
        return np.stack(columns, 1)

    def remap_dataset_ids(self, ids: Any) -> np.ndarray:
        """Maps raw dataset ids (``dataset_ids`` space) to class indices; others → ignore.

        Args:
            ids: (N,) integer raw ids, e.g. NYU40 ids (0 = unannotated) for ScanNet20.

        Returns:
            (N,) int64 class index or ``ignore_index``.
        """
        if self.dataset_ids is None:
            raise ConfigError(f"label set {self.name} has no dataset ids to remap from")
        raw = int_array("ids", ids, (None,))
        table = np.full(max(max(self.dataset_ids), IGNORE_INDEX) + 1, self.ignore_index, np.int64)
        table[np.asarray(self.dataset_ids)] = np.arange(self.num_classes)
        out = np.full(raw.shape, self.ignore_index, np.int64)
        ok = (raw >= 0) & (raw < table.size)
        out[ok] = table[raw[ok]]
        return out


def _simple(
    name: str,
    classes: tuple[str, ...],
    prompts: Optional[tuple[str, ...]] = None,
    **kwargs: Any,
) -> LabelSet:
    return LabelSet(name, classes, prompts or classes, tuple(range(len(classes))), **kwargs)


# --- ScanNet ---------------------------------------------------------------------------------

#: NYU40 ids of the ScanNet20 benchmark classes (ScanNet's VALID_CLASS_IDS_20).
SCANNET20_NYU40_IDS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)
_SCANNET20 = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink",
    "bathtub", "otherfurniture",
)  # fmt: skip
# OpenScene's evaluation prompts "other" for "otherfurniture".
SCANNET20 = _simple(
    "scannet20",
    _SCANNET20,
    (*_SCANNET20[:-1], "other"),
    dataset_ids=SCANNET20_NYU40_IDS,
)

#: ScanNet category ids of the ScanNet200 benchmark classes (ScanNet's VALID_CLASS_IDS_200).
SCANNET200_IDS = (
    1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14, 15, 16, 17, 18, 19, 21, 22, 23, 24, 26, 27, 28, 29,
    31, 32, 33, 34, 35, 36, 38, 39, 40, 41, 42, 44, 45, 46, 47, 48, 49, 50, 51, 52, 54, 55, 56, 57,
    58, 59, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 82, 84, 86,
    87, 88, 89, 90, 93, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 106, 107, 110, 112, 115,
    116, 118, 120, 121, 122, 125, 128, 130, 131, 132, 134, 136, 138, 139, 140, 141, 145, 148, 154,
    155, 156, 157, 159, 161, 163, 165, 166, 168, 169, 170, 177, 180, 185, 188, 191, 193, 195, 202,
    208, 213, 214, 221, 229, 230, 232, 233, 242, 250, 261, 264, 276, 283, 286, 300, 304, 312, 323,
    325, 331, 342, 356, 370, 392, 395, 399, 408, 417, 488, 540, 562, 570, 572, 581, 609, 748, 776,
    1156, 1163, 1164, 1165, 1166, 1167, 1168, 1169, 1170, 1171, 1172, 1173, 1174, 1175, 1176, 1178,
    1179, 1180, 1181, 1182, 1183, 1184, 1185, 1186, 1187, 1188, 1189, 1190, 1191,
)  # fmt: skip
_SCANNET200 = (
    "wall", "chair", "floor", "table", "door", "couch", "cabinet", "shelf", "desk", "office chair",
    "bed", "pillow", "sink", "picture", "window", "toilet", "bookshelf", "monitor", "curtain",
    "book", "armchair", "coffee table", "box", "refrigerator", "lamp", "kitchen cabinet", "towel",
    "clothes", "tv", "nightstand", "counter", "dresser", "stool", "cushion", "plant", "ceiling",
    "bathtub", "end table", "dining table", "keyboard", "bag", "backpack", "toilet paper",
    "printer", "tv stand", "whiteboard", "blanket", "shower curtain", "trash can", "closet",
    "stairs", "microwave", "stove", "shoe", "computer tower", "bottle", "bin", "ottoman", "bench",
    "board", "washing machine", "mirror", "copier", "basket", "sofa chair", "file cabinet", "fan",
    "laptop", "shower", "paper", "person", "paper towel dispenser", "oven", "blinds", "rack",
    "plate", "blackboard", "piano", "suitcase", "rail", "radiator", "recycling bin", "container",
    "wardrobe", "soap dispenser", "telephone", "bucket", "clock", "stand", "light",
    "laundry basket", "pipe", "clothes dryer", "guitar", "toilet paper holder", "seat", "speaker",
    "column", "bicycle", "ladder", "bathroom stall", "shower wall", "cup", "jacket", "storage bin",
    "coffee maker", "dishwasher", "paper towel roll", "machine", "mat", "windowsill", "bar",
    "toaster", "bulletin board", "ironing board", "fireplace", "soap dish", "kitchen counter",
    "doorframe", "toilet paper dispenser", "mini fridge", "fire extinguisher", "ball", "hat",
    "shower curtain rod", "water cooler", "paper cutter", "tray", "shower door", "pillar", "ledge",
    "toaster oven", "mouse", "toilet seat cover dispenser", "furniture", "cart",
    "storage container", "scale", "tissue box", "light switch", "crate", "power outlet",
    "decoration", "sign", "projector", "closet door", "vacuum cleaner", "candle", "plunger",
    "stuffed animal", "headphones", "dish rack", "broom", "guitar case", "range hood", "dustpan",
    "hair dryer", "water bottle", "handicap bar", "purse", "vent", "shower floor", "water pitcher",
    "mailbox", "bowl", "paper bag", "alarm clock", "music stand", "projector screen", "divider",
    "laundry detergent", "bathroom counter", "object", "bathroom vanity", "closet wall",
    "laundry hamper", "bathroom stall door", "ceiling light", "trash bin", "dumbbell",
    "stair rail", "tube", "bathroom cabinet", "cd case", "closet rod", "coffee kettle",
    "structure", "shower head", "keyboard piano", "case of water bottles", "coat rack",
    "storage organizer", "folded chair", "fire alarm", "power strip", "calendar", "poster",
    "potted plant", "luggage", "mattress",
)  # fmt: skip
SCANNET200 = _simple("scannet200", _SCANNET200, dataset_ids=SCANNET200_IDS)

# --- NYU40 -----------------------------------------------------------------------------------

_NYU40 = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror",
    "floor mat", "clothes", "ceiling", "books", "refrigerator", "television", "paper", "towel",
    "shower curtain", "box", "whiteboard", "person", "night stand", "toilet", "sink", "lamp",
    "bathtub", "bag", "otherstructure", "otherfurniture", "otherprop",
)  # fmt: skip
# Prompts: the supplement says "book"; the three "other*" classes are spelled out.
_NYU40_PROMPTS = tuple(
    {"books": "book", "otherstructure": "other structure", "otherfurniture": "other furniture",
     "otherprop": "other prop"}.get(n, n)
    for n in _NYU40
)  # fmt: skip
#: The supplement's split (by point count), as NYU40 class names.
NYU40_HEAD = (
    "wall", "floor", "cabinet", "bed", "chair", "bathtub", "table", "door", "toilet", "bookshelf",
    "curtain", "ceiling",
)  # fmt: skip
NYU40_COMMON = (
    "sofa", "counter", "desk", "dresser", "refrigerator", "shelves", "shower curtain",
    "night stand", "window", "picture", "sink", "floor mat",
)  # fmt: skip
NYU40_TAIL = (
    "blinds", "mirror", "clothes", "pillow", "books", "box", "whiteboard", "lamp", "towel", "bag",
    "person", "television",
)  # fmt: skip
NYU40 = _simple(
    "nyu40",
    _NYU40,
    _NYU40_PROMPTS,
    groups=tuple(
        (g, tuple(_NYU40.index(n) for n in names))
        for g, names in (("head", NYU40_HEAD), ("common", NYU40_COMMON), ("tail", NYU40_TAIL))
    ),
    dataset_ids=tuple(range(1, 41)),
)

# --- Matterport3D ----------------------------------------------------------------------------

_MATTERPORT21 = (*_SCANNET20[:-1], "other", "ceiling")
MATTERPORT21 = _simple("matterport21", _MATTERPORT21)
# The 160 most common NYU classes of Matterport3D's category mapping, most common first; the
# K = 40 and 80 sets are its prefixes (as OpenScene's preprocessing builds them).
_MATTERPORT160 = (
    "wall", "door", "ceiling", "floor", "picture", "window", "chair", "pillow", "lamp", "cabinet",
    "curtain", "table", "plant", "mirror", "towel", "sink", "shelves", "sofa", "bed",
    "night stand", "toilet", "column", "banister", "stairs", "stool", "vase", "television", "pot",
    "desk", "box", "coffee table", "counter", "bench", "garbage bin", "fireplace", "clothes",
    "bathtub", "book", "air vent", "faucet", "photo", "toilet paper", "fan", "railing",
    "sculpture", "dresser", "rug", "ottoman", "bottle", "refridgerator", "bookshelf", "wardrobe",
    "pipe", "monitor", "stand", "drawer", "container", "light switch", "purse", "door way",
    "basket", "chandelier", "oven", "clock", "stove", "washing machine", "shower curtain",
    "fire alarm", "bin", "chest", "microwave", "blinds", "bowl", "tissue box", "plate", "tv stand",
    "shoe", "heater", "headboard", "bucket", "candle", "flower pot", "speaker", "furniture",
    "sign", "air conditioner", "fire extinguisher", "curtain rod", "floor mat", "printer",
    "telephone", "blanket", "handle", "shower head", "soap", "keyboard", "thermostat", "radiator",
    "kitchen island", "paper towel", "sheet", "glass", "dishwasher", "cup", "ladder",
    "garage door", "hat", "exit sign", "piano", "board", "rope", "ball", "excercise equipment",
    "hanger", "candlestick", "light", "scale", "bag", "laptop", "treadmill", "guitar",
    "display case", "toilet paper holder", "bar", "tray", "urn", "decorative plate", "pool table",
    "jacket", "bottle of soap", "water cooler", "utensil", "tea pot", "stuffed animal",
    "paper towel dispenser", "lamp shade", "car", "toilet brush", "doll", "drum", "whiteboard",
    "range hood", "candelabra", "toy", "foot rest", "soap dish", "placemat", "cleaner", "computer",
    "knob", "paper", "projector", "coat hanger", "case", "pan", "luggage", "trinket", "chimney",
    "person", "alarm",
)  # fmt: skip
MATTERPORT40 = _simple("matterport40", _MATTERPORT160[:40])
MATTERPORT80 = _simple("matterport80", _MATTERPORT160[:80])
MATTERPORT160 = _simple("matterport160", _MATTERPORT160)

# --- nuScenes --------------------------------------------------------------------------------

_NUSCENES16 = (
    "barrier", "bicycle", "bus", "car", "construction vehicle", "motorcycle", "pedestrian",
    "traffic cone", "trailer", "truck", "driveable surface", "other flat", "sidewalk", "terrain",
    "manmade", "vegetation",
)  # fmt: skip
#: Table A1 of the supplement: the 43 unambiguous prompt names of each nuScenes class.
NUSCENES16_PROMPTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("barrier", ("barrier", "barricade")),
    ("bicycle", ("bicycle",)),
    ("bus", ("bus",)),
    ("car", ("car",)),
    ("construction vehicle", ("bulldozer", "excavator", "concrete mixer", "crane", "dump truck")),
    ("motorcycle", ("motorcycle",)),
    ("pedestrian", ("pedestrian", "person")),
    ("traffic cone", ("traffic cone",)),
    ("trailer", ("trailer", "semi trailer", "cargo container", "shipping container",
                 "freight container")),
    ("truck", ("truck",)),
    ("driveable surface", ("road",)),
    ("other flat", ("curb", "traffic island", "traffic median")),
    ("sidewalk", ("sidewalk",)),
    ("terrain", ("grass", "grassland", "lawn", "meadow", "turf", "sod")),
    ("manmade", ("building", "wall", "pole", "awning")),
    ("vegetation", ("tree", "trunk", "tree trunk", "bush", "shrub", "plant", "flower", "woods")),
)  # fmt: skip
NUSCENES16 = LabelSet(
    "nuscenes16",
    _NUSCENES16,
    tuple(p for _, ps in NUSCENES16_PROMPTS for p in ps),
    tuple(_NUSCENES16.index(c) for c, ps in NUSCENES16_PROMPTS for _ in ps),
)

LABEL_SETS: dict[str, LabelSet] = {
    s.name: s
    for s in (
        SCANNET20,
        SCANNET200,
        NYU40,
        MATTERPORT21,
        MATTERPORT40,
        MATTERPORT80,
        MATTERPORT160,
        NUSCENES16,
    )
}


def get_label_set(name: str) -> LabelSet:
    """The label set registered as ``name`` (case-insensitive), e.g. ``"scannet20"``."""
    try:
        return LABEL_SETS[name.lower()]
    except KeyError:
        raise ConfigError(
            f"unknown label set {name!r}; valid: {', '.join(sorted(LABEL_SETS))}"
        ) from None


def nyu40_to_scannet20(nyu40_ids: Any) -> np.ndarray:
    """Maps NYU40 ids (1..40, 0 = unannotated) to ScanNet20 indices 0..19, the rest to 255.

    This is the ScanNet benchmark's mapping (and OpenScene's ``remapper``): the 20 valid NYU40 ids
    :data:`SCANNET20_NYU40_IDS` in order, every other value ignored.
    """
    return SCANNET20.remap_dataset_ids(nyu40_ids)


def nyu40_to_index(nyu40_ids: Any) -> np.ndarray:
    """Maps NYU40 ids 1..40 to NYU40 class indices 0..39; 0 and anything else to 255."""
    return NYU40.remap_dataset_ids(nyu40_ids)


__all__ = [
    "IGNORE_INDEX",
    "LABEL_SETS",
    "MATTERPORT21",
    "MATTERPORT40",
    "MATTERPORT80",
    "MATTERPORT160",
    "NUSCENES16",
    "NUSCENES16_PROMPTS",
    "NYU40",
    "NYU40_COMMON",
    "NYU40_HEAD",
    "NYU40_TAIL",
    "PROMPT_TEMPLATE",
    "SCANNET20",
    "SCANNET20_NYU40_IDS",
    "SCANNET200",
    "SCANNET200_IDS",
    "LabelSet",
    "get_label_set",
    "nyu40_to_index",
    "nyu40_to_scannet20",
]
