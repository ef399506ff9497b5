"""Pictures of results: coloured PLY files and PNG renderings with a legend or a colour bar.

The PNG is a software point splat (no OpenGL, no display): an oblique "dollhouse" view from above
with a z-buffer. For rooms, the top of the height range (the ceiling) is cut so the interior shows.
"""

from __future__ import annotations

import colorsys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from plyfile import PlyData, PlyElement

from ggsd._types import PathLike
from ggsd._validate import float_array
from ggsd.io import atomic_save


def palette(count: int) -> np.ndarray:
    """(count, 3) uint8 distinct colours (golden-ratio hues), deterministic."""
    hues = (np.arange(count) * 0.618033988749895) % 1.0
    rows = [
        colorsys.hsv_to_rgb(h, 0.65 + 0.35 * ((i % 3) / 2), 0.95 - 0.25 * (i % 2))
        for i, h in enumerate(hues)
    ]
    return (np.asarray(rows).reshape(-1, 3) * 255).round().astype(np.uint8)


_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [72, 40, 120],
        [62, 74, 137],
        [49, 104, 142],
        [38, 130, 142],
        [31, 158, 137],
        [53, 183, 121],
        [110, 206, 88],
        [181, 222, 43],
        [253, 231, 37],
    ],
    dtype=np.float64,
)


def colormap(values: np.ndarray) -> np.ndarray:
    """(N,) values in [0, 1] → (N, 3) uint8 viridis colours."""
    v = np.clip(np.nan_to_num(np.asarray(values, np.float64)), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    low = np.floor(v).astype(int).clip(0, len(_VIRIDIS) - 2)
    frac = (v - low)[:, None]
    return ((1 - frac) * _VIRIDIS[low] + frac * _VIRIDIS[low + 1]).round().astype(np.uint8)


def write_ply(
    path: PathLike,
    points: np.ndarray,
    colors: np.ndarray,
    *,
    scalars: Optional[dict[str, np.ndarray]] = None,
) -> Path:
    """Writes a binary PLY point cloud with uint8 colours and extra per-point properties.

    Args:
        path: output file (written atomically).
        points: (N, 3) float positions, metres.
        colors: (N, 3) uint8 RGB.
        scalars: extra per-point properties, e.g. ``{"label": (N,) int, "score": (N,) float}``.
    """
    pts = float_array("points", points, (None, 3))
    cols = np.asarray(colors, np.uint8).reshape(-1, 3)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    extra = scalars or {}
    for name, values in extra.items():
        kind = "i4" if np.issubdtype(np.asarray(values).dtype, np.integer) else "f4"
        fields.append((name, kind))
    vertex = np.empty(len(pts), dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    vertex["red"], vertex["green"], vertex["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    for name, values in extra.items():
        vertex[name] = np.asarray(values).reshape(-1)
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=False)
    atomic_save(path, ply.write)
    return Path(path)


def splat(
    points: np.ndarray,
    colors: np.ndarray,
    *,
    width: int = 960,
    height: int = 720,
    elevation_deg: float = 55.0,
    azimuth_deg: float = 30.0,
    cut_ceiling: bool = True,
) -> np.ndarray:
    """(height, width, 3) uint8 oblique splat of the points on a white background."""
    pts = float_array("points", points, (None, 3), np.float64)
    cols = np.asarray(colors, np.uint8).reshape(-1, 3)
    image = np.full((height, width, 3), 255, np.uint8)
    if len(pts) == 0:
        return image
    if cut_ceiling:
        z = pts[:, 2]
        keep = z <= z.min() + 0.85 * (z.max() - z.min() + 1e-9)
        pts, cols = pts[keep], cols[keep]
    centred = pts - pts.mean(axis=0)
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    rot_z = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    # Camera looks down at `elevation` degrees: rotate about x so that +z tilts towards the viewer.
    rot_x = np.array([[1, 0, 0], [0, np.sin(e), np.cos(e)], [0, -np.cos(e), np.sin(e)]])
    view = centred @ rot_z.T @ rot_x.T  # x right, y up on screen, z towards the viewer
    extent = np.ptp(view[:, :2], axis=0) + 1e-9
    scale = 0.92 * min(width / extent[0], height / extent[1])
    centre = (view[:, :2].max(axis=0) + view[:, :2].min(axis=0)) / 2
    view[:, :2] -= centre
    col = np.round(width / 2 + view[:, 0] * scale).astype(int)
    row = np.round(height / 2 - view[:, 1] * scale).astype(int)
    depth = -view[:, 2]  # smaller = nearer the viewer
    for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):  # 2×2 splats fill the gaps
        r, c = row + dr, col + dc
        ok = (r >= 0) & (r < height) & (c >= 0) & (c < width)
        pixel = r[ok] * width + c[ok]
        order = np.lexsort((depth[ok], pixel))
        first = order[np.unique(pixel[order], return_index=True)[1]]
        flat = image.reshape(-1, 3)
        if dr == dc == 0:
            flat[pixel[first]] = cols[ok][first]
        else:
            unset = (flat[pixel[first]] == 255).all(axis=1)
            flat[pixel[first][unset]] = cols[ok][first][unset]
    return image


def _save_png(path: PathLike, image: np.ndarray) -> Path:
    from PIL import Image

    atomic_save(path, lambda handle: Image.fromarray(image).save(handle, format="PNG"))
    return Path(path)


def render_labels_png(
    path: PathLike,
    points: np.ndarray,
    labels: np.ndarray,
    names: Sequence[str],
    colors: np.ndarray,
    *,
    title: str = "",
) -> Path:
    """PNG of per-point labels with a legend of the classes that occur."""
    from PIL import Image, ImageDraw

    labels = np.asarray(labels, np.int64)
    point_colors = np.where((labels >= 0)[:, None], colors[np.clip(labels, 0, None)], 160).astype(
        np.uint8
    )
    scene = splat(points, point_colors)
    present = [i for i in range(len(names)) if (labels == i).any()]
    panel = Image.new("RGB", (260, scene.shape[0]), "white")
    draw = ImageDraw.Draw(panel)
    y = 12
    if title:
        draw.text((10, y), title, fill=(0, 0, 0))
        y += 22
    for i in present:
        share = float((labels == i).mean())
        draw.rectangle(
            [10, y, 28, y + 14], fill=tuple(int(v) for v in colors[i]), outline=(0, 0, 0)
        )
        draw.text((36, y + 1), f"{names[i]} ({100 * share:.1f}%)", fill=(0, 0, 0))
        y += 20
        if y > scene.shape[0] - 20:
            break
    combined = np.concatenate([scene, np.asarray(panel)], axis=1)
    return _save_png(path, combined)


def render_heatmap_png(
    path: PathLike, points: np.ndarray, values: np.ndarray, *, title: str = ""
) -> Path:
    """PNG of a per-point score (min–max normalised, viridis) with a colour bar."""
    from PIL import Image, ImageDraw

    v = np.asarray(values, np.float64)
    low, high = float(np.nanmin(v)), float(np.nanmax(v))
    norm = (v - low) / (high - low) if high > low else np.zeros_like(v)
    scene = splat(points, colormap(norm))
    panel = Image.new("RGB", (160, scene.shape[0]), "white")
    draw = ImageDraw.Draw(panel)
    if title:
        draw.text((10, 12), title[:24], fill=(0, 0, 0))
    top, bottom = 50, scene.shape[0] - 50
    ramp = colormap(np.linspace(1, 0, bottom - top))
    for k, colour in enumerate(ramp):
        draw.line([(20, top + k), (50, top + k)], fill=tuple(int(c) for c in colour))
    draw.text((58, top - 6), f"{high:.3f}", fill=(0, 0, 0))
    draw.text((58, bottom - 6), f"{low:.3f}", fill=(0, 0, 0))
    combined = np.concatenate([scene, np.asarray(panel)], axis=1)
    return _save_png(path, combined)


#: Colour of points without a label in a panel (the teacher's unseen points, ignored classes).
NO_LABEL_COLOR = (160, 160, 160)


def render_comparison_png(
    path: PathLike,
    points: np.ndarray,
    panels: Sequence[tuple[str, np.ndarray]],
    names: Sequence[str],
    colors: np.ndarray,
    *,
    panel_width: int = 640,
    panel_height: int = 480,
    share_of: int = 0,
) -> Path:
    """PNG of one scene labelled several ways, side by side, with one legend.

    Every panel is the same oblique view of the same points (:func:`splat`), coloured by its
    own labels with the same palette, so that the panels compare point by point.

    Args:
        path: output file (written atomically).
        points: (N, 3) float positions, metres.
        panels: ``(title, labels)`` pairs, left to right; labels are (N,) integers, class
            indices in ``0..len(names)-1`` or −1 for no label (drawn grey).
        names: the K class names.
        colors: (K, 3) uint8 colour per class (e.g. :func:`palette`).
        panel_width: width of each panel in pixels (>= 64).
        panel_height: height of each panel's picture in pixels (>= 64), under its title.
        share_of: index of the panel (e.g. the ground truth's) whose share of the points the
            legend gives for each class.

    Returns:
        ``path``. The legend lists the classes that occur in any panel.
    """
    from PIL import Image, ImageDraw

    pts = float_array("points", points, (None, 3), np.float64)
    k = len(names)
    if k == 0:
        raise ValueError("names must name at least one class")
    cols = np.asarray(colors)
    if cols.shape != (k, 3):
        raise ValueError(f"colors must have shape ({k}, 3) for {k} names, got {cols.shape}")
    if not panels:
        raise ValueError("panels must hold at least one (title, labels) pair")
    if panel_width < 64 or panel_height < 64:
        raise ValueError(f"panel size must be >= 64 pixels, got {panel_width}x{panel_height}")
    if not 0 <= share_of < len(panels):
        raise ValueError(f"share_of must index one of the {len(panels)} panels, got {share_of}")
    checked = []
    for title, labels in panels:
        lab = np.asarray(labels)
        if lab.shape != (len(pts),) or not np.issubdtype(lab.dtype, np.integer):
            raise ValueError(
                f"labels of panel {title!r} must be ({len(pts)},) integers, got "
                f"{lab.shape} {lab.dtype}"
            )
        if lab.size and (lab.min() < -1 or lab.max() >= k):
            raise ValueError(
                f"labels of panel {title!r} must lie in -1..{k - 1}, got {lab.min()}..{lab.max()}"
            )
        checked.append((str(title), lab.astype(np.int64)))
    table = np.vstack([cols.astype(np.uint8), np.asarray([NO_LABEL_COLOR], np.uint8)])
    header = 28
    images = []
    for title, lab in checked:
        scene = splat(
            pts, table[np.where(lab >= 0, lab, k)], width=panel_width, height=panel_height
        )
        tile = Image.new("RGB", (panel_width, panel_height + header), "white")
        tile.paste(Image.fromarray(scene), (0, header))
        ImageDraw.Draw(tile).text((10, 8), title, fill=(0, 0, 0))
        images.append(np.asarray(tile))
    present = [i for i in range(k) if any((lab == i).any() for _, lab in checked)]
    first = checked[share_of][1]
    panel = Image.new("RGB", (240, panel_height + header), "white")
    draw = ImageDraw.Draw(panel)
    y = 8
    for i in present:
        draw.rectangle([10, y, 28, y + 14], fill=tuple(int(v) for v in cols[i]), outline=(0, 0, 0))
        share = float((first == i).mean()) if len(first) else 0.0
        draw.text((36, y + 1), f"{names[i]} ({100 * share:.1f}%)", fill=(0, 0, 0))
        y += 20
        if y > panel_height + header - 40:
            break
    draw.rectangle([10, y, 28, y + 14], fill=NO_LABEL_COLOR, outline=(0, 0, 0))
    draw.text((36, y + 1), "no label / unseen", fill=(0, 0, 0))
    return _save_png(path, np.concatenate([*images, np.asarray(panel)], axis=1))
