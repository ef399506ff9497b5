//! Built-in per-view point weightings for a weighted fusion (an extra: the paper averages the
//! views with equal weight).

use rayon::prelude::*;

use crate::camera::Camera;
use crate::error::{check_finite, rows_of, GeomError, Result};
use crate::parallel::{self, CHUNK};

/// A built-in per-view weighting of the points (an extra, off by default: the paper averages the
/// views with equal weight). The weight of view `v` for point `p` multiplies its feature sample
/// in the sums and its count in the denominator, giving the weighted mean
/// `Σ_v w_v f_v / Σ_v w_v`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ViewWeighting {
    /// `|cos θ|`, θ the angle between the point's normal and the ray from the camera centre to
    /// the point: views that face the surface count more than grazing ones. Normals need not
    /// be unit length nor oriented; a zero normal (no orientation known) gives weight 1. A
    /// view exactly edge-on (weight 0) counts as not seeing the point.
    ViewingAngle,
    /// `1 / max(d, 1 mm)`, `d` the distance (metres) from the camera centre: near views, which
    /// resolve the point with more pixels, count more.
    InverseDistance,
    /// The product of both.
    ViewingAngleOverDistance,
}

/// Distances below this (metres) are clamped in [`ViewWeighting::InverseDistance`].
pub const MIN_WEIGHTING_DISTANCE: f64 = 1e-3;

/// `(N,)` weights of one view for `points` (`(N, 3)` world metres) seen by `camera`: the
/// [`ViewWeighting`] where `visible`, 0 elsewhere. `normals` (`(N, 3)`, any length, any sign)
/// are required by the viewing-angle weightings and ignored otherwise.
///
/// Errors: shapes that do not match `points`, non-finite points or normals, missing normals.
///
/// ```
/// use ggsd_geom::{view_weights, Camera, ViewWeighting};
/// let k = [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0];
/// let eye = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
/// let cam = Camera::new(&k, &eye, [480, 640]).unwrap();
/// // A point 2 m ahead on a surface tilted by 60°, and one the camera does not see.
/// let points = [0.0, 0.0, 2.0, 0.0, 0.0, 3.0];
/// let normals = [0.0, 3f32.sqrt() / 2.0, -0.5, 0.0, 0.0, 1.0];
/// let w = view_weights(
///     &points, Some(&normals), &cam, &[true, false], ViewWeighting::ViewingAngleOverDistance,
/// )
/// .unwrap();
/// assert!((w[0] - 0.25).abs() < 1e-6 && w[1] == 0.0);
/// ```
pub fn view_weights(
    points: &[f64],
    normals: Option<&[f32]>,
    camera: &Camera,
    visible: &[bool],
    weighting: ViewWeighting,
) -> Result<Vec<f32>> {
    let n = rows_of("points", points.len(), 3)?;
    check_finite("points", points)?;
    if visible.len() != n {
        return Err(GeomError::shape(
            "visible",
            format!("({n},)"),
            format!("({},)", visible.len()),
        ));
    }
    let by_angle = weighting != ViewWeighting::InverseDistance;
    let normals = if by_angle {
        let normals = normals.ok_or_else(|| {
            GeomError::value("normals", "are required by the viewing-angle weighting")
        })?;
        if normals.len() != 3 * n {
            return Err(GeomError::shape(
                "normals",
                format!("({n}, 3) (as points)"),
                format!("{} values", normals.len()),
            ));
        }
        check_finite("normals", normals)?;
        Some(normals)
    } else {
        None
    };
    let by_distance = weighting != ViewWeighting::ViewingAngle;
    let centre = camera.center();
    let mut weights = vec![0.0_f32; n];
    parallel::install(|| {
        weights
            .par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(chunk, out)| {
                for (j, w) in out.iter_mut().enumerate() {
                    let i = chunk * CHUNK + j;
                    if !visible[i] {
                        continue;
                    }
                    let ray = [0, 1, 2].map(|a| points[3 * i + a] - centre[a]);
                    let distance = ray.iter().map(|r| r * r).sum::<f64>().sqrt();
                    let mut weight = 1.0;
                    if let Some(normals) = normals {
                        let normal = [0, 1, 2].map(|a| f64::from(normals[3 * i + a]));
                        let length = normal.iter().map(|v| v * v).sum::<f64>().sqrt();
                        if length > 0.0 && distance > 0.0 {
                            let dot: f64 = (0..3).map(|a| normal[a] * ray[a]).sum();
                            weight *= (dot / (length * distance)).abs().min(1.0);
                        }
                    }
                    if by_distance {
                        weight /= distance.max(MIN_WEIGHTING_DISTANCE);
                    }
                    *w = weight as f32;
                }
            });
    });
    Ok(weights)
}
