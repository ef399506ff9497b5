//! Normal estimation by PCA over a radius-limited k-nearest-neighbour neighbourhood.
//!
//! Entry point: [`estimate_normals`]. It follows Open3D's `estimate_normals` with
//! `KDTreeSearchParamHybrid(radius, max_nn)`: the neighbourhood of a point is its (at most
//! `max_neighbors`) nearest points strictly within `radius` (the point itself included), the normal
//! the eigenvector of the neighbourhood's covariance with the smallest eigenvalue (nalgebra's
//! symmetric eigen-solver). Differences from Open3D, on purpose:
//! * the sign is canonical instead of arbitrary: the largest-magnitude component of every normal is
//!   positive (ties: z before y before x), so results are deterministic and comparable;
//! * a point with fewer than 3 neighbours (no plane defined) gets `(0, 0, 1)`, as in Open3D.

use parry3d::na::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::error::{check_finite, check_positive, rows_of, GeomError, Result};
use crate::grid::Grid;
use crate::parallel::{self, CHUNK};

/// Grid cell edge in units of the search radius (measured fastest on room scans: fewer cell
/// lookups outweigh the extra candidates).
pub(crate) const GRID_CELLS_PER_RADIUS: f64 = 2.0;

/// The normal given to points whose neighbourhood defines no plane.
const FALLBACK: [f32; 3] = [0.0, 0.0, 1.0];

/// Unit normals `(N, 3)` row-major of `points` (`(N, 3)` row-major, metres).
///
/// `radius` (metres, > 0) bounds the neighbourhood, `max_neighbors` (≥ 3) caps its size (the
/// nearest ones are kept; ties by row). Empty input gives empty output.
///
/// ```
/// // Points on the plane z = 0.5: normals are +z.
/// let points: Vec<f32> = (0..100).flat_map(|i| [(i % 10) as f32 * 0.1, (i / 10) as f32 * 0.1, 0.5]).collect();
/// let normals = ggsd_geom::estimate_normals(&points, 0.25, 30).unwrap();
/// assert!(normals.chunks(3).all(|n| (n[2] - 1.0).abs() < 1e-5));
/// ```
pub fn estimate_normals(points: &[f32], radius: f32, max_neighbors: usize) -> Result<Vec<f32>> {
    rows_of("points", points.len(), 3)?;
    check_finite("points", points)?;
    check_positive("radius", radius.into())?;
    if max_neighbors < 3 {
        return Err(GeomError::value(
            "max_neighbors",
            format!("must be >= 3 (a plane needs 3 points), got {max_neighbors}"),
        ));
    }
    let grid = Grid::new("points", points, GRID_CELLS_PER_RADIUS * f64::from(radius))?;
    Ok(normals_with_grid(points, &grid, radius, max_neighbors))
}

/// [`estimate_normals`] on validated input with a grid built over `points`.
pub(crate) fn normals_with_grid(
    points: &[f32],
    grid: &Grid,
    radius: f32,
    max_neighbors: usize,
) -> Vec<f32> {
    // Queries run in the grid's cell order (cache-friendly) and are scattered back by row.
    let in_cell_order = normals_of_rows(points, grid, grid.order(), radius, max_neighbors);
    let mut normals = vec![0f32; points.len()];
    for (&row, n) in grid.order().iter().zip(in_cell_order) {
        normals[3 * row as usize..3 * row as usize + 3].copy_from_slice(&n);
    }
    normals
}

/// The [`estimate_normals`] normal of each of `rows` of `points` (a grid built over `points`),
/// in the order of `rows`.
pub(crate) fn normals_of_rows(
    points: &[f32],
    grid: &Grid,
    rows: &[u32],
    radius: f32,
    max_neighbors: usize,
) -> Vec<[f32; 3]> {
    let r2 = radius * radius;
    parallel::install(|| {
        rows.par_iter()
            .with_min_len(CHUNK / 8)
            .map_init(Vec::new, |near: &mut Vec<(f32, u32, [f32; 3])>, &row| {
                let p = &points[3 * row as usize..3 * row as usize + 3];
                near.clear();
                // Keep the coordinates with the candidates: gathering them again by row would
                // be a cache miss per neighbour.
                grid.for_each_in_box(p, f64::from(radius), |row, q| {
                    let d2 = dist2_f32(p, q);
                    if d2 < r2 {
                        near.push((d2, row, *q));
                    }
                });
                if near.len() > max_neighbors {
                    near.select_nth_unstable_by(max_neighbors - 1, |a, b| {
                        a.0.total_cmp(&b.0).then(a.1.cmp(&b.1))
                    });
                    near.truncate(max_neighbors);
                }
                plane_normal(near.iter().map(|&(_, _, q)| q)).unwrap_or(FALLBACK)
            })
            .collect()
    })
}

/// Squared distance in `f32` (neighbour selection: an `f32` cloud's own precision).
#[inline]
fn dist2_f32(p: &[f32], q: &[f32; 3]) -> f32 {
    let (x, y, z) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
    x * x + y * y + z * z
}

#[inline]
pub(crate) fn dist2(p: &[f32], q: &[f32]) -> f64 {
    (0..3).map(|a| f64::from(p[a] - q[a]).powi(2)).sum()
}

/// The least-squares plane normal of a set of points (the covariance eigenvector of the smallest
/// eigenvalue), canonically signed, or `None` for fewer than 3 points or a degenerate covariance.
///
/// The covariance is accumulated in `f64`, centred on the first point: raw `f32` second moments of
/// points metres away from the origin lose the centimetre-scale spread that defines the normal.
pub(crate) fn plane_normal(points: impl Iterator<Item = [f32; 3]>) -> Option<[f32; 3]> {
    let (_, cov) = centred_covariance(points)?;
    smallest_eigenvector(&cov).map(|n| canonical([n[0] as f32, n[1] as f32, n[2] as f32]))
}

/// Mean and covariance (`f64`, see [`plane_normal`]) of at least 3 points, else `None`.
pub(crate) fn centred_covariance(
    points: impl Iterator<Item = [f32; 3]>,
) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let mut anchor: Option<Vector3<f64>> = None;
    let mut sum = Vector3::zeros();
    let mut outer = Matrix3::zeros();
    let mut count = 0usize;
    for p in points {
        let v = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let a = *anchor.get_or_insert(v);
        let d = v - a;
        sum += d;
        outer += d * d.transpose();
        count += 1;
    }
    if count < 3 {
        return None;
    }
    let n = count as f64;
    let mean = sum / n;
    let cov = outer / n - mean * mean.transpose();
    Some((anchor.unwrap_or_default() + mean, cov))
}

/// The unit eigenvector of the smallest eigenvalue of a symmetric 3×3 matrix; `None` when the
/// matrix is zero or not finite (all points coincide).
pub(crate) fn smallest_eigenvector(cov: &Matrix3<f64>) -> Option<Vector3<f64>> {
    if !cov.iter().all(|v| v.is_finite()) || cov.iter().all(|&v| v == 0.0) {
        return None;
    }
    let eigen = SymmetricEigen::new(*cov);
    let mut best = 0;
    for i in 1..3 {
        if eigen.eigenvalues[i] < eigen.eigenvalues[best] {
            best = i;
        }
    }
    let v = eigen.eigenvectors.column(best).into_owned();
    let norm = v.norm();
    (norm.is_finite() && norm > 0.0).then(|| v / norm)
}

/// The unit eigenvector of the smallest eigenvalue of a symmetric positive semi-definite 3×3
/// matrix in closed form, as PCL's `eigen33` (and Eigen's `computeDirect`) computes it: the
/// eigenvalues are the roots of the characteristic cubic (trigonometric solution, on the matrix
/// shifted by its mean eigenvalue and scaled to entries in `[−1, 1]`), the eigenvector the
/// largest cross product of two rows of `cov − λ_min·I`. About 10× faster than the iterative
/// [`SymmetricEigen`]. `None` when that eigenvector is not defined to working precision: the two
/// smallest eigenvalues closer than about `1e-6` of the matrix's scale (collinear or coincident
/// points, an isotropic blob), or a non-finite matrix.
pub(crate) fn smallest_eigenvector_direct(cov: &Matrix3<f64>) -> Option<Vector3<f64>> {
    if !cov.iter().all(|v| v.is_finite()) {
        return None;
    }
    let shift = cov.trace() / 3.0;
    let mut m = *cov - Matrix3::identity() * shift;
    let scale = m.amax();
    if scale <= 0.0 {
        return None;
    }
    m /= scale;
    // Characteristic polynomial x³ − c2·x² + c1·x − c0 of the shifted, scaled matrix.
    let (a, b, c) = (m[(0, 0)], m[(1, 1)], m[(2, 2)]);
    let (d, e, f) = (m[(1, 0)], m[(2, 0)], m[(2, 1)]);
    let c0 = a * b * c + 2.0 * d * e * f - a * f * f - b * e * e - c * d * d;
    let c1 = a * b - d * d + a * c - e * e + b * c - f * f;
    let c2 = a + b + c;
    let c2_over_3 = c2 / 3.0;
    let a_over_3 = ((c2 * c2_over_3 - c1) / 3.0).max(0.0);
    let half_b = 0.5 * (c0 + c2_over_3 * (2.0 * c2_over_3 * c2_over_3 - c1));
    let q = (a_over_3 * a_over_3 * a_over_3 - half_b * half_b).max(0.0);
    let rho = a_over_3.sqrt();
    let theta = q.sqrt().atan2(half_b) / 3.0;
    let (sin, cos) = theta.sin_cos();
    let smallest = c2_over_3 - rho * (cos + 3f64.sqrt() * sin);
    let k = m - Matrix3::identity() * smallest;
    let rows = [
        k.row(0).transpose(),
        k.row(1).transpose(),
        k.row(2).transpose(),
    ];
    let crosses = [
        rows[0].cross(&rows[1]),
        rows[0].cross(&rows[2]),
        rows[1].cross(&rows[2]),
    ];
    let mut best = crosses[0];
    for candidate in &crosses[1..] {
        if candidate.norm_squared() > best.norm_squared() {
            best = *candidate;
        }
    }
    // |cross| ≈ the product of the other two (scaled) eigenvalue gaps, the larger of which is
    // ≥ 1: below 1e-12 the smallest eigenvalue is not separated from the next one.
    let norm2 = best.norm_squared();
    (norm2.is_finite() && norm2 > 1e-12).then(|| best / norm2.sqrt())
}

/// Flips `n` so that its largest-magnitude component is positive (ties: z, then y, then x).
pub(crate) fn canonical(n: [f32; 3]) -> [f32; 3] {
    let mut axis = 2;
    for a in [1, 0] {
        if n[a].abs() > n[axis].abs() {
            axis = a;
        }
    }
    if n[axis] < 0.0 {
        [-n[0], -n[1], -n[2]]
    } else {
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normal_of_tilted_plane() {
        let normal = Vector3::new(1.0f64, 2.0, 2.0) / 3.0;
        let u = Vector3::new(2.0f64, -1.0, 0.0).normalize();
        let w = normal.cross(&u);
        let points: Vec<[f32; 3]> = (0..50)
            .map(|i| {
                let (a, b) = (f64::from(i % 7) * 0.1, f64::from(i / 7) * 0.1);
                let p = Vector3::new(100.0, -50.0, 3.0) + u * a + w * b;
                [p[0] as f32, p[1] as f32, p[2] as f32]
            })
            .collect();
        let n = plane_normal(points.into_iter()).unwrap();
        let dot: f64 = (0..3).map(|a| f64::from(n[a]) * normal[a]).sum();
        assert!(dot.abs() > 0.9999, "{n:?}");
    }

    #[test]
    fn direct_eigenvector_matches_the_iterative_solver() {
        let mut unit = crate::test_rng::unit(0x9E37_79B9_7F4A_7C15);
        let mut uniform = || unit() - 0.5;
        for trial in 0..2000 {
            // Flattened random clouds (plane-like, as voxel neighbourhoods are) and full ones,
            // far from the origin and at centimetre scale.
            let flat = if trial % 2 == 0 { 0.05 } else { 1.0 };
            let points: Vec<[f32; 3]> = (0..12)
                .map(|_| {
                    let v = Vector3::new(uniform(), uniform(), uniform() * flat) * 0.04;
                    [
                        (v[0] + 3.0) as f32,
                        (v[1] - 2.0) as f32,
                        (v[2] + 1.0) as f32,
                    ]
                })
                .collect();
            let (_, cov) = centred_covariance(points.into_iter()).unwrap();
            let reference = smallest_eigenvector(&cov).unwrap();
            let eigen = SymmetricEigen::new(cov);
            let mut values = [
                eigen.eigenvalues[0],
                eigen.eigenvalues[1],
                eigen.eigenvalues[2],
            ];
            values.sort_by(f64::total_cmp);
            let direct = smallest_eigenvector_direct(&cov).unwrap();
            assert!((direct.norm() - 1.0).abs() < 1e-12);
            // Eigenvector error ≈ rounding / eigenvalue gap.
            let gap = (values[1] - values[0]) / values[2];
            let tolerance = (1e-12 / (gap * gap)).max(1e-10);
            assert!(
                1.0 - direct.dot(&reference).abs() < tolerance,
                "trial {trial}: {direct:?} vs {reference:?}, gap {gap}"
            );
        }
        // Undefined normals: coincident, collinear points; an isotropic matrix.
        let line = (0..5).map(|i| [i as f32 * 0.01, 2.0 * i as f32 * 0.01, 0.5]);
        let (_, cov) = centred_covariance(line).unwrap();
        assert_eq!(smallest_eigenvector_direct(&cov), None);
        assert_eq!(smallest_eigenvector_direct(&Matrix3::zeros()), None);
        assert_eq!(smallest_eigenvector_direct(&Matrix3::identity()), None);
        assert_eq!(
            smallest_eigenvector_direct(&(Matrix3::identity() * f64::NAN)),
            None
        );
    }

    #[test]
    fn rejects_bad_input() {
        assert!(estimate_normals(&[0.0; 4], 0.1, 30).is_err());
        assert!(estimate_normals(&[f32::NAN, 0.0, 0.0], 0.1, 30).is_err());
        assert!(estimate_normals(&[0.0; 3], 0.0, 30).is_err());
        assert!(estimate_normals(&[0.0; 3], 0.1, 2).is_err());
        assert_eq!(
            estimate_normals(&[0.0; 3], 0.1, 3).unwrap(),
            FALLBACK.to_vec()
        );
    }
}
