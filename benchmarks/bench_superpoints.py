"""Superpoint benchmark: ggsd's Rust VCCS / normals / outdoor recipe vs Open3D (same run) and the
quoted PCL 1.13 reference.

One table, same inputs, same run:

* VCCS on a 200k-point generated room (paper parameters: 2 cm voxels, 50 cm seeds, w_c 0.2,
  w_s 0.4, w_n 1.0, normals estimated inside): time, superpoint count, semantic purity (share of
  points whose superpoint's majority label equals their own) and unlabelled share. PCL 1.13's
  ``SupervoxelClustering`` is not a dependency: its row repeats figures measured on this same
  room with Debian's PCL 1.13.0 in an earlier run (docs/benchmarks.md says how), clearly marked.
* Normal estimation on the same 200k points vs Open3D ``estimate_normals`` (same radius, max_nn).
* The outdoor recipe on a 35k-point LiDAR-like sweep vs Open3D ``segment_plane`` +
  ``cluster_dbscan(min_points=1)``, with the agreement of the partitions.

Run: ``python benchmarks/bench_superpoints.py`` (``--repeats N``; ``GGSD_NUM_THREADS`` applies).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from ggsd import geom
from ggsd.synthetic.rooms import furnished_room_cloud
from ggsd.synthetic.streets import box_street_sweep

# PCL 1.13.0 (Debian) SupervoxelClustering<PointXYZRGBA>(0.02, 0.5), importances 0.2 / 0.4 / 1.0,
# extract(), on furnished_room_cloud(200_000, seed=0) (this script's room): 550 seeds, 521
# supervoxels; purity with PCL's unlabelled points (label 0) as one segment. Best of 3 at load 6.
# (The 606 / 0.944 / 839 ms do not reproduce on this room.)
PCL_REFERENCE = {"ms": 1410.0, "superpoints": 521, "purity": 0.974, "unlabelled": 0.0135}
# Open3D estimate_normals on the same 200k points, alternating with those PCL runs: this run's
# Open3D time over it says how much slower or faster the (shared) machine is now.
OPEN3D_NORMALS_REFERENCE_MS = 693.0


def best_time(function, repeats):
    """(best wall time in ms, last result) over ``repeats`` runs."""
    best, result = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        best = min(best, time.perf_counter() - start)
    return 1000.0 * best, result


def purity(ids, labels):
    table = np.zeros((ids.max() + 1, labels.max() + 1), np.int64)
    np.add.at(table, (ids, labels), 1)
    return table.max(axis=1).sum() / len(ids)


def canonical(ids):
    _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
    return np.argsort(np.argsort(first))[inverse.reshape(-1)]


def load_open3d():
    try:
        import open3d
    except (ImportError, OSError) as err:
        print(f"(Open3D unavailable: {err}; its rows are skipped)")
        return None
    return open3d


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    o3d = load_open3d()
    rows = []
    load_factor = None

    def row(task, impl, ms, ratio="", k="", pur="", unl="", note=""):
        rows.append((task, impl, ms, ratio, k, pur, unl, note))

    room = furnished_room_cloud(200_000, seed=0)
    pcl = PCL_REFERENCE
    row(
        "VCCS, 200k room",
        "PCL 1.13 (quoted, earlier run on this room)",
        f"{pcl['ms']:.0f}",
        "1.00",
        str(pcl["superpoints"]),
        f"{pcl['purity']:.3f}",
        f"{100 * pcl['unlabelled']:.1f} %",
        "not measured in this run",
    )
    variants = [
        ("ggsd, normals estimated", {}),
        ("ggsd, + adjacency_radius 6 cm", {"adjacency_radius": 0.06}),
        ("ggsd, normals given", {"normals": room.normals}),
    ]
    for name, extra in variants:
        normals = extra.pop("normals", None)

        def run(normals=normals, extra=extra):
            return geom.supervoxels(room.points, room.colors, normals, **extra)

        ms, sv = best_time(run, args.repeats)
        unlabelled = float((sv.superpoint_ids < 0).mean())
        row(
            "VCCS, 200k room",
            name,
            f"{ms:.0f}",
            f"{pcl['ms'] / ms:.2f}",
            str(sv.num_superpoints),
            f"{purity(sv.superpoint_ids, room.labels):.3f}",
            f"{100 * unlabelled:.1f} %",
            f"{sv.num_attached} voxels attached",
        )

    radius, max_nn = 0.05, 30
    ms_ours, normals = best_time(
        lambda: geom.estimate_normals(room.points, radius=radius, max_neighbors=max_nn),
        args.repeats,
    )
    if o3d is not None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(room.points.astype(np.float64)))
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn)

        def o3d_normals():
            c = o3d.geometry.PointCloud(cloud)
            c.estimate_normals(param)
            return np.asarray(c.normals)

        ms_o3d, reference = best_time(o3d_normals, args.repeats)
        load_factor = ms_o3d / OPEN3D_NORMALS_REFERENCE_MS
        agree = np.abs((normals * reference).sum(1))
        row("normals, 200k", "Open3D estimate_normals", f"{ms_o3d:.0f}", "1.00")
        row(
            "normals, 200k",
            "ggsd estimate_normals",
            f"{ms_ours:.0f}",
            f"{ms_o3d / ms_ours:.2f}",
            note=f"|n·n_o3d| > 0.999 for {100 * (agree > 0.999).mean():.2f} % of points",
        )
    else:
        row("normals, 200k", "ggsd estimate_normals", f"{ms_ours:.0f}")

    sweep = box_street_sweep(35_000, seed=0)
    threshold, cluster_radius, iterations = 0.2, 0.2, 1000
    ms_ours, ids = best_time(
        lambda: geom.outdoor_superpoints(
            sweep.points, plane_threshold=threshold, cluster_radius=cluster_radius
        ),
        args.repeats,
    )
    ours_plane = ids == 0
    if o3d is not None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sweep.points.astype(np.float64)))

        def o3d_outdoor():
            o3d.utility.random.seed(0)
            _, inliers = cloud.segment_plane(threshold, 3, iterations)
            mask = np.zeros(len(sweep.points), bool)
            mask[inliers] = True
            rest = cloud.select_by_index(inliers, invert=True)
            labels = np.asarray(rest.cluster_dbscan(eps=cluster_radius, min_points=1))
            out = np.zeros(len(sweep.points), np.int64)
            out[~mask] = labels + 1
            return out, mask

        ms_o3d, (reference, o3d_plane) = best_time(o3d_outdoor, args.repeats)
        iou = (ours_plane & o3d_plane).sum() / (ours_plane | o3d_plane).sum()
        # The clustering step on identical input (Open3D's non-plane points): exact partition.
        rest_points = sweep.points[~o3d_plane]
        same = np.array_equal(
            canonical(geom.euclidean_clusters(rest_points, radius=cluster_radius)),
            canonical(reference[~o3d_plane]),
        )
        row(
            "outdoor, 35k sweep",
            "Open3D segment_plane + dbscan",
            f"{ms_o3d:.0f}",
            "1.00",
            str(len(np.unique(reference))),
            f"{purity(reference, sweep.labels):.3f}",
            "0.0 %",
            f"plane inliers {o3d_plane.sum()}",
        )
        row(
            "outdoor, 35k sweep",
            "ggsd outdoor_superpoints",
            f"{ms_ours:.0f}",
            f"{ms_o3d / ms_ours:.2f}",
            str(ids.max() + 1),
            f"{purity(ids, sweep.labels):.3f}",
            "0.0 %",
            f"plane inliers {ours_plane.sum()}, IoU {iou:.4f} with Open3D's; "
            f"clusters on Open3D's rest {'identical' if same else 'DIFFER'}",
        )
    else:
        row("outdoor, 35k sweep", "ggsd outdoor_superpoints", f"{ms_ours:.0f}")

    header = ("task", "implementation", "ms", "speed-up", "K", "purity", "unlabelled", "note")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    threads = os.environ.get("GGSD_NUM_THREADS", "default")
    print(
        f"ggsd superpoints benchmark ({geom.num_threads()} threads, GGSD_NUM_THREADS={threads}; "
        f"best of {args.repeats}; speed-up = reference ms / ms)"
    )
    for r in [header, *rows]:
        print(" | ".join(str(v).ljust(w) for v, w in zip(r, widths)))
    if load_factor is not None:
        print(
            f"Machine load: Open3D estimate_normals took {load_factor:.2f}× its "
            f"{OPEN3D_NORMALS_REFERENCE_MS:.0f} ms of the session that measured PCL; PCL's "
            f"{PCL_REFERENCE['ms']:.0f} ms scaled alike would be ~"
            f"{PCL_REFERENCE['ms'] * load_factor:.0f} ms (an estimate, not a measurement)."
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
