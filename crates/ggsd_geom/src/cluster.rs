//! Euclidean clustering: connected components of the "distance < radius" graph.
//!
//! Entry point: [`euclidean_clusters`]. Neighbours come from the shared [`Grid`] with cells of edge
//! `radius` (27 cells per query), never an O(N²) scan; components are merged with a lock-free
//! union-find whose roots are always the smallest row of their component, so the partition and
//! the numbering (clusters in order of their first point) do not depend on the thread count.

use std::sync::atomic::{AtomicU32, Ordering};

use rayon::prelude::*;

use crate::error::{check_finite, check_positive, rows_of, Result};
use crate::grid::Grid;
use crate::normals::dist2;
use crate::parallel::{self, CHUNK};
use crate::ransac::{ransac_plane, PlaneFit};

/// The cluster label of points in clusters smaller than `min_size`.
pub const NOISE: i64 = -1;

/// Cluster id per point of `points` (`(N, 3)` row-major, metres): two points are in the same
/// cluster when a chain of points, each strictly closer than `radius` metres to the next, joins
/// them (Open3D's `cluster_dbscan(eps=radius, min_points=1)` up to label permutation).
///
/// Clusters are numbered `0..K-1` in the order of their first point. Points of clusters with
/// fewer than `min_size` points get [`NOISE`] (`-1`); with `min_size <= 1` every point is labelled.
/// Empty input gives empty output.
///
/// ```
/// let points = [0.0, 0.0, 0.0, 0.15, 0.0, 0.0, 1.0, 0.0, 0.0, 0.3, 0.0, 0.0];
/// let ids = ggsd_geom::euclidean_clusters(&points, 0.2, 1).unwrap();
/// assert_eq!(ids, vec![0, 0, 1, 0]);
/// ```
pub fn euclidean_clusters(points: &[f32], radius: f32, min_size: usize) -> Result<Vec<i64>> {
    rows_of("points", points.len(), 3)?;
    check_finite("points", points)?;
    check_positive("radius", radius.into())?;
    let grid = Grid::new("points", points, f64::from(radius))?;
    let roots = components(points, &grid, f64::from(radius));
    Ok(number_components(&roots, min_size))
}

/// The outdoor superpoints of [`outdoor_superpoints`].
#[derive(Debug, Clone, PartialEq)]
pub struct OutdoorSuperpoints {
    /// `(N,)` superpoint id per point: `0` is the plane (the road), `1..K-1` the Euclidean
    /// clusters of the other points in the order of their first point.
    pub superpoint_ids: Vec<i64>,
    /// The plane fit (its `inliers` are the points of superpoint 0).
    pub plane: PlaneFit,
    /// Number of superpoints K.
    pub num_superpoints: usize,
}

/// The supplement's outdoor recipe: the largest RANSAC plane ([`ransac_plane`] with
/// `plane_threshold`, `iterations`, `probability`, `seed`) is one superpoint, the remaining points are split
/// into [`euclidean_clusters`] at `cluster_radius` (every point labelled).
pub fn outdoor_superpoints(
    points: &[f32],
    plane_threshold: f32,
    cluster_radius: f32,
    iterations: usize,
    probability: f64,
    seed: u64,
) -> Result<OutdoorSuperpoints> {
    check_positive("cluster_radius", cluster_radius.into())?;
    let plane = ransac_plane(points, plane_threshold, iterations, probability, seed)?;
    let rest: Vec<f32> = points
        .chunks_exact(3)
        .zip(&plane.inliers)
        .filter(|(_, &inlier)| !inlier)
        .flat_map(|(p, _)| [p[0], p[1], p[2]])
        .collect();
    let clusters = euclidean_clusters(&rest, cluster_radius, 1)?;
    // The plane always has inliers (its 3 sample points), so ids are 0..K-1 without gaps.
    let num_clusters = clusters.iter().max().map_or(0, |&c| c as usize + 1);
    let mut rest_ids = clusters.into_iter();
    let superpoint_ids = plane
        .inliers
        .iter()
        .map(|&inlier| {
            if inlier {
                0
            } else {
                rest_ids.next().map_or(0, |c| c + 1)
            }
        })
        .collect();
    Ok(OutdoorSuperpoints {
        superpoint_ids,
        plane,
        num_superpoints: 1 + num_clusters,
    })
}

/// The root (smallest row) of each point's component.
fn components(points: &[f32], grid: &Grid, radius: f64) -> Vec<u32> {
    let n = points.len() / 3;
    let r2 = radius * radius;
    let parent: Vec<AtomicU32> = (0..n as u32).map(AtomicU32::new).collect();
    parallel::install(|| {
        (0..n)
            .into_par_iter()
            .with_min_len(CHUNK / 4)
            .for_each(|i| {
                let p = &points[3 * i..3 * i + 3];
                grid.for_each_near(p, 1, |j, q| {
                    let j = j as usize;
                    if j > i && dist2(p, q) < r2 {
                        union(&parent, i as u32, j as u32);
                    }
                });
            });
    });
    (0..n as u32).map(|i| find(&parent, i)).collect()
}

fn find(parent: &[AtomicU32], mut x: u32) -> u32 {
    loop {
        let p = parent[x as usize].load(Ordering::Acquire);
        if p == x {
            return x;
        }
        let gp = parent[p as usize].load(Ordering::Acquire);
        // Path halving; a failed exchange only means someone else shortened it first.
        let _ = parent[x as usize].compare_exchange(p, gp, Ordering::AcqRel, Ordering::Acquire);
        x = gp;
    }
}

/// Links the larger root under the smaller one, so every root is its component's minimum row.
fn union(parent: &[AtomicU32], a: u32, b: u32) {
    let (mut a, mut b) = (a, b);
    loop {
        a = find(parent, a);
        b = find(parent, b);
        if a == b {
            return;
        }
        let (lo, hi) = if a < b { (a, b) } else { (b, a) };
        if parent[hi as usize]
            .compare_exchange(hi, lo, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
        {
            return;
        }
    }
}

/// Numbers components `0..K-1` by first row; components under `min_size` rows become [`NOISE`].
pub(crate) fn number_components(roots: &[u32], min_size: usize) -> Vec<i64> {
    let mut size = vec![0usize; roots.len()];
    for &r in roots {
        size[r as usize] += 1;
    }
    let mut id = vec![NOISE; roots.len()];
    let mut next = 0i64;
    roots
        .iter()
        .map(|&r| {
            let r = r as usize;
            if size[r] < min_size {
                return NOISE;
            }
            if id[r] == NOISE {
                id[r] = next;
                next += 1;
            }
            id[r]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_size_marks_small_clusters() {
        let points = [0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 5.0, 0.0, 0.0];
        assert_eq!(
            euclidean_clusters(&points, 0.2, 2).unwrap(),
            vec![0, 0, NOISE]
        );
        assert!(euclidean_clusters(&points, 0.0, 1).is_err());
        assert!(euclidean_clusters(&[], 0.2, 1).unwrap().is_empty());
    }
}
