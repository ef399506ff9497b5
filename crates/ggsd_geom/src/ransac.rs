//! RANSAC plane fitting with a least-squares refit.
//!
//! Entry point: [`ransac_plane`]. Each hypothesis is the plane through 3 rows drawn by a
//! counter-based generator (`splitmix64` of the seed and the hypothesis index), so the
//! hypotheses are the same whatever the thread count and are scored in parallel batches, with
//! Open3D's early termination (stop once an all-inlier sample was drawn with `probability`). Collinear or
//! repeated samples are skipped. The best hypothesis (most inliers, ties: the earlier one) is
//! refitted by least squares (PCA of its inliers, nalgebra), and the refit is kept while it does
//! not lose inliers. The returned mask is exactly the points within `threshold` of the returned
//! plane.

use parry3d::na::Vector3;
use rayon::prelude::*;

use crate::error::{check_finite, check_positive, rows_of, GeomError, Result};
use crate::hash::mix64;
use crate::normals::{centred_covariance, smallest_eigenvector};
use crate::parallel;

/// Least-squares refits tried after the RANSAC search (each re-selects the inliers).
const REFITS: usize = 3;
/// Hypotheses scored per parallel batch between two early-termination checks.
const BATCH: usize = 64;

/// Iterations that draw at least one all-inlier 3-sample with `probability`, for an inlier
/// share `inliers / n` (the standard RANSAC bound `log(1 − p) / log(1 − w³)`).
fn needed_iterations(inliers: usize, n: usize, probability: f64) -> usize {
    let w3 = (inliers as f64 / n as f64).powi(3);
    if probability >= 1.0 || w3 <= 0.0 {
        return usize::MAX;
    }
    if w3 >= 1.0 {
        return 1;
    }
    let k = (1.0 - probability).ln() / (1.0 - w3).ln();
    if k.is_finite() {
        k.ceil().max(1.0) as usize
    } else {
        usize::MAX
    }
}

/// A plane `a·x + b·y + c·z + d = 0` and the points within the threshold of it.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneFit {
    /// `[a, b, c, d]` with `(a, b, c)` a unit normal, signed so that its largest-magnitude
    /// component is positive (ties: c, then b, then a); `d` in metres.
    pub plane: [f32; 4],
    /// `(N,)` whether each point lies within the threshold of `plane`.
    pub inliers: Vec<bool>,
    /// Number of `true` entries of `inliers`.
    pub num_inliers: usize,
}

/// Fits the plane with the most points within `threshold` metres of it to `points` (`(N, 3)`
/// row-major, metres, N ≥ 3), trying at most `iterations` random 3-point hypotheses drawn with
/// `seed`; it stops early once an all-inlier sample has been drawn with `probability` (Open3D's
/// default is `0.999_999_99`; `1.0` always runs all `iterations`).
///
/// Errors: fewer than 3 points, non-finite values, `threshold <= 0`, `iterations == 0`,
/// `probability` outside `(0, 1]`, or no non-degenerate sample (all points collinear).
///
/// ```
/// let points: Vec<f32> = (0..200)
///     .flat_map(|i| [(i % 20) as f32 * 0.1, (i / 20) as f32 * 0.1, if i % 10 == 3 { 1.0 } else { 0.0 }])
///     .collect();
/// let fit = ggsd_geom::ransac_plane(&points, 0.01, 100, 0.999_999_99, 0).unwrap();
/// assert_eq!(fit.num_inliers, 180);
/// assert!((fit.plane[2] - 1.0).abs() < 1e-6 && fit.plane[3].abs() < 1e-6);
/// ```
pub fn ransac_plane(
    points: &[f32],
    threshold: f32,
    iterations: usize,
    probability: f64,
    seed: u64,
) -> Result<PlaneFit> {
    let n = rows_of("points", points.len(), 3)?;
    if n < 3 {
        return Err(GeomError::value(
            "points",
            format!("must have at least 3 rows to fit a plane, got {n}"),
        ));
    }
    check_finite("points", points)?;
    check_positive("threshold", threshold.into())?;
    if iterations == 0 {
        return Err(GeomError::value("iterations", "must be >= 1, got 0"));
    }
    if !(probability > 0.0 && probability <= 1.0) {
        return Err(GeomError::value(
            "probability",
            format!("must be in (0, 1], got {probability}"),
        ));
    }
    let row = |i: usize| Vector3::new(points[3 * i], points[3 * i + 1], points[3 * i + 2]);
    // Hypotheses run in fixed batches scored in parallel; after each batch the standard RANSAC
    // bound (as Open3D's `segment_plane`) says how many are needed to draw an all-inlier
    // sample with `probability`. Batches are fixed, so the result is thread-count independent.
    let mut best: Option<(usize, usize, [f32; 4])> = None;
    let mut required = iterations;
    let mut done = 0;
    while done < required {
        let end = (done + BATCH).min(required);
        let batch_best = parallel::install(|| {
            (done..end)
                .into_par_iter()
                .filter_map(|it| {
                    let plane = hypothesis(n, seed, it as u64, row)?;
                    Some((count_inliers(points, &plane, threshold), it, plane))
                })
                // Most inliers; among equals, the earliest hypothesis.
                .max_by(|a, b| a.0.cmp(&b.0).then(b.1.cmp(&a.1)))
        });
        if let Some(candidate) = batch_best {
            if best.is_none_or(|b| candidate.0 > b.0) {
                best = Some(candidate);
            }
        }
        done = end;
        if let Some((count, _, _)) = best {
            required = required.min(needed_iterations(count, n, probability));
        }
    }
    let best = best.ok_or_else(|| {
        GeomError::value(
            "points",
            format!(
                "no non-degenerate 3-point sample in {iterations} iterations \
                 (are all points collinear or repeated?)"
            ),
        )
    })?;
    let (mut count, mut plane) = (best.0, best.2);
    for _ in 0..REFITS {
        let mask = inlier_mask(points, &plane, threshold);
        let Some(refit) = least_squares(points, &mask) else {
            break;
        };
        let refit_count = count_inliers(points, &refit, threshold);
        // Stop when the refit loses inliers or has converged (same inliers).
        if refit_count <= count
            && (refit_count < count
                || refit
                    .iter()
                    .zip(&plane)
                    .all(|(a, b)| a.to_bits() == b.to_bits()))
        {
            break;
        }
        (count, plane) = (refit_count, refit);
    }
    let inliers = inlier_mask(points, &plane, threshold);
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    Ok(PlaneFit {
        plane,
        inliers,
        num_inliers,
    })
}

/// The plane through 3 rows drawn for hypothesis `it`, or `None` for a degenerate sample.
fn hypothesis(
    n: usize,
    seed: u64,
    it: u64,
    row: impl Fn(usize) -> Vector3<f32>,
) -> Option<[f32; 4]> {
    let draw =
        |k: u64| (mix64(seed ^ mix64(it.wrapping_mul(3).wrapping_add(k))) % n as u64) as usize;
    let (i, j, k) = (draw(0), draw(1), draw(2));
    if i == j || j == k || i == k {
        return None;
    }
    // f64: the cross product of two short edges far from the origin loses digits in f32.
    let to64 = |v: Vector3<f32>| v.map(f64::from);
    let (a, b, c) = (to64(row(i)), to64(row(j)), to64(row(k)));
    let (e1, e2) = (b - a, c - a);
    let normal = e1.cross(&e2);
    let norm = normal.norm();
    // Collinear (or coincident) samples: the normal is undefined.
    if norm.is_nan() || norm <= 1e-9 * e1.norm() * e2.norm() {
        return None;
    }
    let u = normal / norm;
    Some(signed_plane(u, -u.dot(&a)))
}

/// `[u, d]` signed like [`crate::normals::canonical`] (largest-magnitude component positive).
fn signed_plane(u: Vector3<f64>, d: f64) -> [f32; 4] {
    let mut axis = 2;
    for a in [1, 0] {
        if u[a].abs() > u[axis].abs() {
            axis = a;
        }
    }
    let s = if u[axis] < 0.0 { -1.0 } else { 1.0 };
    [
        (s * u[0]) as f32,
        (s * u[1]) as f32,
        (s * u[2]) as f32,
        (s * d) as f32,
    ]
}

#[inline]
fn distance(p: &[f32], plane: &[f32; 4]) -> f32 {
    (plane[0] * p[0] + plane[1] * p[1] + plane[2] * p[2] + plane[3]).abs()
}

fn count_inliers(points: &[f32], plane: &[f32; 4], threshold: f32) -> usize {
    points
        .chunks_exact(3)
        .filter(|p| distance(p, plane) < threshold)
        .count()
}

fn inlier_mask(points: &[f32], plane: &[f32; 4], threshold: f32) -> Vec<bool> {
    parallel::install(|| {
        points
            .par_chunks_exact(3)
            .map(|p| distance(p, plane) < threshold)
            .collect()
    })
}

/// The least-squares plane of the masked points (through their centroid, normal = smallest
/// covariance eigenvector), or `None` when they do not define one.
fn least_squares(points: &[f32], mask: &[bool]) -> Option<[f32; 4]> {
    let selected = points
        .chunks_exact(3)
        .zip(mask)
        .filter(|(_, &m)| m)
        .map(|(p, _)| [p[0], p[1], p[2]]);
    let (centroid, cov) = centred_covariance(selected)?;
    let u = smallest_eigenvector(&cov)?;
    Some(signed_plane(u, -u.dot(&centroid)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_input() {
        assert!(ransac_plane(&[0.0; 6], 0.1, 10, 1.0, 0).is_err());
        assert!(ransac_plane(&[0.0; 9], 0.0, 10, 1.0, 0).is_err());
        assert!(ransac_plane(&[0.0; 9], 0.1, 0, 1.0, 0).is_err());
        assert!(ransac_plane(&[0.0; 9], 0.1, 10, 0.0, 0).is_err());
        assert!(ransac_plane(&[0.0; 9], 0.1, 10, f64::NAN, 0).is_err());
        // Collinear: no plane.
        let line: Vec<f32> = (0..30)
            .flat_map(|i| [i as f32, 2.0 * i as f32, 0.0])
            .collect();
        assert!(ransac_plane(&line, 0.1, 50, 1.0, 0).is_err());
    }
}
