//! A point cloud regrouped into spatially compact blocks with bounding boxes, so that a camera
//! projects only the blocks that can reach its image (frustum culling).
//!
//! Entry point: [`PointBlocks::new`], then [`crate::FusionAccumulator::add_view_from_blocks`]
//! (or the crate-internal projection) once per view. Built once per cloud: the points are sorted
//! along a Z-order (Morton) curve of a 64³ grid over their bounding box and cut into runs of
//! [`BLOCK_POINTS`]; nearby points share a block, so a view that sees a fifth of a room skips
//! most blocks after testing their eight corners.
//!
//! Culling is exact: a block is skipped only when every corner lies strictly outside one of the
//! frustum's half-spaces (in front of the camera; inside the image minus the border, widened by
//! a pixel), so that no point of the box can project onto a pixel the projection keeps. The
//! points of the other blocks are projected by the same code as [`crate::project_points`], so
//! pixels and visibility are bitwise those of the plain projection.

use rayon::prelude::*;

use crate::camera::Camera;
use crate::error::{check_finite, rows_of, Result};
use crate::sort::radix_sort;

/// Points per block (the projection's inner block, see `camera.rs`).
pub const BLOCK_POINTS: usize = 256;

/// Cells per axis of the Morton grid (6 bits per axis: an 18-bit code, sorted in two radix
/// passes; cells of ~10 cm in a 6 m room, smaller than a block).
const GRID: f64 = 64.0;

/// A point cloud in blocks of [`BLOCK_POINTS`] spatially close points.
#[derive(Debug, Clone)]
pub struct PointBlocks {
    /// `(N, 3)` row-major coordinates, metres, in block order.
    pub(crate) coords: Vec<f64>,
    /// `(N,)` the original index of each point in block order.
    pub(crate) ids: Vec<usize>,
    /// Per block, `[min x, min y, min z, max x, max y, max z]`.
    pub(crate) bounds: Vec<[f64; 6]>,
}

impl PointBlocks {
    /// Regroups `points` (`(N, 3)` row-major, world metres).
    ///
    /// Errors: `points` not `(N, 3)` or non-finite.
    pub fn new(points: &[f64]) -> Result<Self> {
        let n = rows_of("points", points.len(), 3)?;
        check_finite("points", points)?;
        let mut low = [f64::INFINITY; 3];
        let mut high = [f64::NEG_INFINITY; 3];
        for p in points.chunks_exact(3) {
            for a in 0..3 {
                low[a] = low[a].min(p[a]);
                high[a] = high[a].max(p[a]);
            }
        }
        let scale = [0, 1, 2].map(|a| {
            let extent = high[a] - low[a];
            if extent > 0.0 {
                (GRID - 1.0) / extent
            } else {
                0.0
            }
        });
        let mut keyed: Vec<(usize, usize)> = crate::parallel::install(|| {
            points
                .par_chunks_exact(3)
                .enumerate()
                .map(|(i, p)| {
                    // In 0..GRID (the cast saturates, and the extremes map to 0 and GRID - 1).
                    let cell = [0, 1, 2].map(|a| ((p[a] - low[a]) * scale[a]) as u32);
                    (morton(cell) as usize, i)
                })
                .collect()
        });
        // Stable: ties keep the point order (deterministic).
        radix_sort(&mut keyed, |&(code, _)| code, 1 << 18, &mut Vec::new());
        let ids: Vec<usize> = keyed.into_iter().map(|(_, i)| i).collect();
        let mut coords = vec![0.0; 3 * n];
        crate::parallel::install(|| {
            coords
                .par_chunks_exact_mut(3)
                .zip(ids.par_iter())
                .for_each(|(c, &i)| c.copy_from_slice(&points[3 * i..3 * i + 3]));
        });
        let bounds = crate::parallel::install(|| {
            coords.par_chunks(3 * BLOCK_POINTS).map(bounds_of).collect()
        });
        Ok(Self {
            coords,
            ids,
            bounds,
        })
    }

    /// Number of points N.
    #[must_use]
    pub fn num_points(&self) -> usize {
        self.ids.len()
    }

    /// Number of blocks.
    #[must_use]
    pub fn num_blocks(&self) -> usize {
        self.bounds.len()
    }

    /// Whether block `b` lies entirely outside the part of `camera`'s frustum that
    /// [`crate::project_points`] keeps with `border` (so that none of its points is visible).
    ///
    /// # Panics
    /// If `b ≥ num_blocks()`.
    #[must_use]
    pub fn is_outside(&self, b: usize, camera: &Camera, border: usize) -> bool {
        let [x0, y0, z0, x1, y1, z1] = self.bounds[b];
        let corners = [
            [x0, y0, z0],
            [x1, y0, z0],
            [x0, y1, z0],
            [x1, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x0, y1, z1],
            [x1, y1, z1],
        ]
        .map(|p| camera.to_camera(p));
        frustum_planes(camera, border).iter().any(|plane| {
            corners.iter().all(|c| {
                let terms = [plane[0] * c[0], plane[1] * c[1], plane[2] * c[2]];
                let value = terms[0] + terms[1] + terms[2];
                // Strictly outside, beyond the rounding error of the evaluation (a corner on
                // the plane, all terms 0, is not outside).
                let scale = terms[0].abs() + terms[1].abs() + terms[2].abs();
                value < -1e-9 * scale
            })
        })
    }
}

/// The half-spaces `a·x + b·y + c·z ≥ 0` (camera coordinates) that every point
/// [`crate::project_points`] keeps lies in: in front of the camera, and projecting inside the
/// image minus `border`, widened by one pixel on each side (a kept pixel `round(u) ≥ border`
/// has `u ≥ border − 1/2`, which leaves a margin of `z/2` in the widened plane).
fn frustum_planes(camera: &Camera, border: usize) -> [[f64; 3]; 5] {
    let b = border as f64 - 1.0;
    let [height, width] = camera.image_size.map(|v| v as f64);
    let (fx, fy, cx, cy, s) = (camera.fx, camera.fy, camera.cx, camera.cy, camera.skew);
    [
        // z > 0.
        [0.0, 0.0, 1.0],
        // u = (fx·x + s·y)/z + cx ≥ b  ⇔  fx·x + s·y + (cx − b)·z ≥ 0 (z > 0).
        [fx, s, cx - b],
        // u ≤ width − b.
        [-fx, -s, width - b - cx],
        // v = fy·y/z + cy ≥ b.
        [0.0, fy, cy - b],
        // v ≤ height − b.
        [0.0, -fy, height - b - cy],
    ]
}

/// `[min x, min y, min z, max x, max y, max z]` of the points `block` (`(n, 3)`).
fn bounds_of(block: &[f64]) -> [f64; 6] {
    let mut b = [
        f64::INFINITY,
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for p in block.chunks_exact(3) {
        for a in 0..3 {
            b[a] = b[a].min(p[a]);
            b[a + 3] = b[a + 3].max(p[a]);
        }
    }
    b
}

/// The Z-order code of a cell: the bits of its coordinates (below 1024) interleaved.
fn morton(cell: [u32; 3]) -> u32 {
    // Spreads the 10 low bits of `v` to every third bit.
    fn spread(v: u32) -> u32 {
        let mut x = v & 0x3ff;
        x = (x | (x << 16)) & 0x0300_00ff;
        x = (x | (x << 8)) & 0x0300_f00f;
        x = (x | (x << 4)) & 0x030c_30c3;
        (x | (x << 2)) & 0x0924_9249
    }
    spread(cell[0]) | (spread(cell[1]) << 1) | (spread(cell[2]) << 2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_interleaves_the_bits() {
        assert_eq!(morton([1, 0, 0]), 1);
        assert_eq!(morton([0, 1, 0]), 2);
        assert_eq!(morton([0, 0, 1]), 4);
        assert_eq!(morton([3, 0, 0]), 0b1001);
        assert_eq!(morton([1023, 1023, 1023]), (1 << 30) - 1);
    }

    #[test]
    fn blocks_hold_every_point_once_within_their_bounds() {
        let mut next = crate::test_rng::unit(7);
        let n = 1000;
        let points: Vec<f64> = (0..3 * n).map(|_| 4.0 * next() - 2.0).collect();
        let blocks = PointBlocks::new(&points).unwrap();
        assert_eq!(blocks.num_points(), n);
        assert_eq!(blocks.num_blocks(), n.div_ceil(BLOCK_POINTS));
        let mut ids = blocks.ids.clone();
        ids.sort_unstable();
        assert_eq!(ids, (0..n).collect::<Vec<_>>());
        for (k, &i) in blocks.ids.iter().enumerate() {
            let p = &blocks.coords[3 * k..3 * k + 3];
            assert_eq!(p, &points[3 * i..3 * i + 3]);
            let b = blocks.bounds[k / BLOCK_POINTS];
            assert!((0..3).all(|a| b[a] <= p[a] && p[a] <= b[a + 3]));
        }
        // A single point, and all points equal (zero extent).
        assert_eq!(PointBlocks::new(&[1.0, 2.0, 3.0]).unwrap().num_blocks(), 1);
        assert!(PointBlocks::new(&[0.0, f64::NAN, 0.0]).is_err());
        assert!(PointBlocks::new(&[0.0, 1.0]).is_err());
    }
}
