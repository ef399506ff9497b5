//! Pinhole cameras and the occlusion-tested projection of points to pixels (OpenScene's fusion,
//! GGSD paper §3.1).
//!
//! Entry points: [`Camera::new`] (validated intrinsics + world-to-camera pose + image size) and
//! [`project_points`].
//!
//! Conventions (`DESIGN.md`): intrinsics `K` are 3×3 row-major `[[fx, s, cx], [0, fy, cy], [0, 0,
//! 1]]`; the pose is a 4×4 row-major world-to-camera matrix (camera looks down +Z, +X right, +Y
//! down); images are `(height, width)`; a point at camera coordinates `(x, y, z)` lands at the
//! continuous pixel `u = (fx·x + s·y)/z + cx` (column), `v = fy·y/z + cy` (row), and on the
//! pixel `(row, col) = (round(v), round(u))`, rounding half to even (NumPy's `np.round`, as
//! OpenScene). Pixel centres are at integer coordinates.
//!
//! Projection runs in `f64`: the pixel a point rounds to, and whether it passes the depth test,
//! are exactly those of a float64 NumPy implementation of the same formulas (tests rely on it).

use rayon::prelude::*;

use crate::error::{check_finite, rows_of, GeomError, Result};
use crate::memory;
use crate::parallel::{self, CHUNK};
use crate::point_blocks::{PointBlocks, BLOCK_POINTS};
use crate::sort::radix_sort;

/// A validated pinhole camera: intrinsics, world-to-camera pose and the image it sees.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Focal lengths in pixels, > 0.
    pub fx: f64,
    /// Focal length along rows, pixels, > 0.
    pub fy: f64,
    /// Principal point column, pixels.
    pub cx: f64,
    /// Principal point row, pixels.
    pub cy: f64,
    /// Skew `K[0, 1]` (0 for every dataset ggsd reads).
    pub skew: f64,
    /// The top 3×4 of the world-to-camera matrix, row-major.
    pub world_to_camera: [f64; 12],
    /// Image `(height, width)` in pixels.
    pub image_size: [usize; 2],
}

impl Camera {
    /// Validates `intrinsics` (9 values, 3×3 row-major), `world_to_camera` (16 values, 4×4
    /// row-major) and `image_size` `(height, width)`.
    ///
    /// Errors: wrong lengths, non-finite values, focal lengths ≤ 0, a `K` whose bottom rows are
    /// not `[0, fy, cy], [0, 0, 1]`, a pose whose last row is not `[0, 0, 0, 1]` or whose 3×3
    /// part is singular, an empty image.
    ///
    /// ```
    /// let k = [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0];
    /// let eye = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    /// let cam = ggsd_geom::Camera::new(&k, &eye, [480, 640]).unwrap();
    /// let p = ggsd_geom::project_points(&[0.0, 0.0, 2.0, 0.0, 0.0, -1.0], &cam, None, 0).unwrap();
    /// assert_eq!(p.pixels, vec![240, 320, -1, -1]);
    /// assert_eq!(p.visible, vec![true, false]);
    /// ```
    // Exact comparisons: the fixed entries of K and of the pose's last row are structural zeros
    // and ones, not computed values.
    #[allow(clippy::float_cmp)]
    pub fn new(
        intrinsics: &[f64],
        world_to_camera: &[f64],
        image_size: [usize; 2],
    ) -> Result<Self> {
        if intrinsics.len() != 9 {
            return Err(GeomError::shape(
                "intrinsics",
                "(3, 3)",
                format!("{} values", intrinsics.len()),
            ));
        }
        if world_to_camera.len() != 16 {
            return Err(GeomError::shape(
                "world_to_camera",
                "(4, 4)",
                format!("{} values", world_to_camera.len()),
            ));
        }
        check_finite("intrinsics", intrinsics)?;
        check_finite("world_to_camera", world_to_camera)?;
        let k = intrinsics;
        for (name, value) in [
            ("fx = intrinsics[0, 0]", k[0]),
            ("fy = intrinsics[1, 1]", k[4]),
        ] {
            if value <= 0.0 {
                return Err(GeomError::value(
                    "intrinsics",
                    format!("focal length {name} must be > 0, got {value}"),
                ));
            }
        }
        if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err(GeomError::value(
                "intrinsics",
                format!(
                    "must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got bottom rows \
                     [{}, _, _], [{}, {}, {}]",
                    k[3], k[6], k[7], k[8]
                ),
            ));
        }
        let m = world_to_camera;
        if m[12] != 0.0 || m[13] != 0.0 || m[14] != 0.0 || m[15] != 1.0 {
            return Err(GeomError::value(
                "world_to_camera",
                format!(
                    "must be an affine 4×4 matrix with last row [0, 0, 0, 1], got [{}, {}, {}, {}]",
                    m[12], m[13], m[14], m[15]
                ),
            ));
        }
        check_invertible("world_to_camera", m)?;
        if image_size[0] == 0 || image_size[1] == 0 {
            return Err(GeomError::value(
                "image_size",
                format!("must be positive (height, width), got {image_size:?}"),
            ));
        }
        let mut rt = [0.0; 12];
        rt.copy_from_slice(&m[..12]);
        Ok(Self {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            skew: k[1],
            world_to_camera: rt,
            image_size,
        })
    }

    /// Camera coordinates `(x, y, z)` of a world point (metres). Evaluated left to right without
    /// fused multiply-adds, like NumPy's elementwise expression `m00*x + m01*y + m02*z + m03`.
    #[inline]
    #[must_use]
    pub fn to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let m = &self.world_to_camera;
        [
            m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3],
            m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7],
            m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11],
        ]
    }

    /// Continuous `(u, v)` = (column, row) of camera coordinates with `z != 0`.
    #[inline]
    #[must_use]
    pub fn to_pixel(&self, c: [f64; 3]) -> [f64; 2] {
        [
            (self.fx * c[0] + self.skew * c[1]) / c[2] + self.cx,
            (self.fy * c[1]) / c[2] + self.cy,
        ]
    }

    /// The camera centre and the world direction of the ray through continuous pixel `(u, v)`,
    /// scaled so that its camera `z` component is 1 (a ray parameter `t` is then the depth `z`).
    #[must_use]
    pub fn ray(&self, u: f64, v: f64) -> ([f64; 3], [f64; 3]) {
        let y = (v - self.cy) / self.fy;
        let x = (u - self.cx - self.skew * y) / self.fx;
        let inv = self.rotation_inverse();
        let direction = mat3_mul(&inv, [x, y, 1.0]);
        (self.center(), direction)
    }

    /// The camera centre in world coordinates, `-A⁻¹ t` for the pose `[A | t]`.
    #[must_use]
    pub fn center(&self) -> [f64; 3] {
        let m = &self.world_to_camera;
        let c = mat3_mul(&self.rotation_inverse(), [m[3], m[7], m[11]]);
        [-c[0], -c[1], -c[2]]
    }

    /// Inverse of the (validated, invertible) 3×3 part of the pose, row-major.
    pub(crate) fn rotation_inverse(&self) -> [f64; 9] {
        let m = &self.world_to_camera;
        let a = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
        let det = det3(&a);
        let cof = [
            a[4] * a[8] - a[5] * a[7],
            a[2] * a[7] - a[1] * a[8],
            a[1] * a[5] - a[2] * a[4],
            a[5] * a[6] - a[3] * a[8],
            a[0] * a[8] - a[2] * a[6],
            a[2] * a[3] - a[0] * a[5],
            a[3] * a[7] - a[4] * a[6],
            a[1] * a[6] - a[0] * a[7],
            a[0] * a[4] - a[1] * a[3],
        ];
        cof.map(|c| c / det)
    }

    /// Image height in pixels.
    #[must_use]
    pub fn height(&self) -> usize {
        self.image_size[0]
    }

    /// Image width in pixels.
    #[must_use]
    pub fn width(&self) -> usize {
        self.image_size[1]
    }
}

fn det3(a: &[f64; 9]) -> f64 {
    a[0] * (a[4] * a[8] - a[5] * a[7]) - a[1] * (a[3] * a[8] - a[5] * a[6])
        + a[2] * (a[3] * a[7] - a[4] * a[6])
}

fn mat3_mul(a: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [
        a[0] * v[0] + a[1] * v[1] + a[2] * v[2],
        a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
        a[6] * v[0] + a[7] * v[1] + a[8] * v[2],
    ]
}

/// Rejects a 4×4 whose 3×3 part is (numerically) singular: `|det| / Π‖rowᵢ‖ < 1e-9` (the ratio is
/// 1 for a rotation and scale-free, so rigid poses in any unit pass).
fn check_invertible(name: &'static str, m: &[f64]) -> Result<()> {
    let a = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
    let norms: f64 = (0..3)
        .map(|r| (a[3 * r].powi(2) + a[3 * r + 1].powi(2) + a[3 * r + 2].powi(2)).sqrt())
        .product();
    let det = det3(&a);
    // A zero row gives 0 / 0 = NaN: singular too.
    let ratio = det.abs() / norms;
    if ratio.is_nan() || ratio < 1e-9 {
        return Err(GeomError::value(
            name,
            format!("must be invertible, its 3×3 part has determinant {det}"),
        ));
    }
    Ok(())
}

/// A depth image, row-major `(height, width)`; the value 0 marks pixels without depth.
#[derive(Debug, Clone, Copy)]
pub enum Depth<'a> {
    /// Integer depth (e.g. ScanNet's uint16 millimetres): metres = value / `scale`.
    Raw {
        /// Depth values, 0 = invalid.
        values: &'a [u16],
        /// Raw units per metre (1000 for ScanNet, 4000 for Matterport), > 0.
        scale: f64,
    },
    /// Depth in metres, finite and `>= 0` (checked by the projections); 0 = no depth.
    Metres(&'a [f32]),
}

impl Depth<'_> {
    fn len(&self) -> usize {
        match self {
            Depth::Raw { values, .. } => values.len(),
            Depth::Metres(values) => values.len(),
        }
    }

    /// Depth in metres at flat pixel `i`, `None` where invalid.
    #[inline]
    fn at(&self, i: usize) -> Option<f64> {
        let d = match self {
            Depth::Raw { values, scale } => f64::from(values[i]) / scale,
            Depth::Metres(values) => f64::from(values[i]),
        };
        (d.is_finite() && d > 0.0).then_some(d)
    }
}

/// The occlusion test: a point at camera depth `z` projecting onto a pixel of depth `D` is visible
/// iff `|z − D| ≤ relative_tolerance·D + absolute_tolerance`.
///
/// OpenScene's code uses `relative_tolerance` 0.25 for ScanNet (the paper's supplement says 0.2)
/// and 0.02 for Matterport; `absolute_tolerance` is ggsd's addition (default 0).
#[derive(Debug, Clone, Copy)]
pub struct DepthTest<'a> {
    /// The depth image, same size as the camera's image.
    pub depth: Depth<'a>,
    /// Tolerance as a fraction of the image depth, ≥ 0.
    pub relative_tolerance: f64,
    /// Tolerance in metres, ≥ 0.
    pub absolute_tolerance: f64,
}

/// Where each point lands in one image.
#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    /// `(N, 2)` row-major `(row, col)` of each point's pixel; `(-1, -1)` where not visible.
    pub pixels: Vec<i64>,
    /// `(N,)` whether the point is visible: in front of the camera (`z > 0`), inside the image
    /// minus the border, and (with depth) passing the occlusion test.
    pub visible: Vec<bool>,
    /// `(N,)` camera `z` of every point in metres (negative behind the camera).
    pub depth: Vec<f32>,
}

/// Projects `points` (`(N, 3)` row-major, world metres) into `camera`'s image.
///
/// A point is visible when `z > 0`, its rounded pixel lies in `border ≤ row < height − border`,
/// `border ≤ col < width − border` (OpenScene cuts a 10-pixel border), and, when `depth` is
/// given, the depth image is valid (non-zero) at that pixel and passes [`DepthTest`].
///
/// Errors: `points` not `(N, 3)` or non-finite, a depth image of the wrong size or with a
/// negative or non-finite pixel (the first is named), negative tolerances or a non-positive depth
/// scale.
pub fn project_points(
    points: &[f64],
    camera: &Camera,
    depth: Option<&DepthTest<'_>>,
    border: usize,
) -> Result<Projection> {
    let n = check_projection(points, camera, depth)?;
    // Fallible: the sizes come from the caller.
    let mut pixels = memory::try_filled("points", "the (N, 2) pixels", 2 * n, -1_i64)?;
    let mut visible = memory::try_filled("points", "the (N,) visibility", n, false)?;
    let mut z_out = memory::try_filled("points", "the (N,) depths", n, 0.0_f32)?;
    let finite = parallel::install(|| {
        pixels
            .par_chunks_mut(2 * CHUNK)
            .zip(visible.par_chunks_mut(CHUNK))
            .zip(z_out.par_chunks_mut(CHUNK))
            .enumerate()
            .map(|(chunk, ((pix, vis), zs))| {
                let first = chunk * CHUNK;
                let coords = &points[3 * first..3 * (first + zs.len())];
                project_chunk(coords, camera, depth, border, |start, block, seen| {
                    let zs = &mut zs[start..];
                    for (out, &z) in zs.iter_mut().zip(&block.z) {
                        *out = z as f32;
                    }
                    for &j in seen {
                        vis[start + j] = true;
                        pix[2 * (start + j)] = block.row[j] as i64;
                        pix[2 * (start + j) + 1] = block.col[j] as i64;
                    }
                })
            })
            .reduce(|| true, |a, b| a & b)
    });
    check_points_finite(finite, points)?;
    Ok(Projection {
        pixels,
        visible,
        depth: z_out,
    })
}

/// The visible points of one view only (see [`project_visible_points`]).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct VisiblePoints {
    /// `(V,)` ascending indices of the visible points into the projected cloud.
    pub indices: Vec<i64>,
    /// `(V, 2)` row-major `(row, col)` of each visible point's pixel.
    pub pixels: Vec<i32>,
}

/// [`project_points`] reduced to its visible points: their indices and `int32` pixels, the same
/// points and pixels as the full form's `visible` mask and `pixels`, without its `(N, 2)` int64
/// pixels, `(N,)` mask and depths (what a caller projecting a cloud into many views, one at a
/// time, keeps anyway). Same visibility rule and errors as [`project_points`].
pub fn project_visible_points(
    points: &[f64],
    camera: &Camera,
    depth: Option<&DepthTest<'_>>,
    border: usize,
) -> Result<VisiblePoints> {
    // Per chunk: its visible points' indices and pixels, and whether its coordinates were
    // finite.
    type Chunk = (Vec<i64>, Vec<i32>, bool);
    check_projection(points, camera, depth)?;
    // A visible pixel lies inside the image, so a side that fits i32 makes every pixel fit.
    if camera
        .image_size
        .iter()
        .any(|&side| i32::try_from(side).is_err())
    {
        return Err(GeomError::value(
            "image_size",
            format!(
                "sides must be at most {} pixels for int32 pixels, got {:?}",
                i32::MAX,
                camera.image_size
            ),
        ));
    }
    let chunks: Vec<Chunk> = parallel::install(|| {
        points
            .par_chunks(3 * CHUNK)
            .enumerate()
            .map(|(chunk, coords)| {
                let first = chunk * CHUNK;
                let (mut indices, mut pixels) = (Vec::new(), Vec::new());
                let finite =
                    project_chunk(coords, camera, depth, border, |start, block, visible| {
                        indices.extend(visible.iter().map(|&j| (first + start + j) as i64));
                        pixels.extend(
                            visible
                                .iter()
                                .flat_map(|&j| [block.row[j] as i32, block.col[j] as i32]),
                        );
                    });
                (indices, pixels, finite)
            })
            .collect()
    });
    check_points_finite(chunks.iter().all(|c| c.2), points)?;
    let total: usize = chunks.iter().map(|c| c.0.len()).sum();
    let mut out = VisiblePoints {
        indices: memory::try_with_capacity("points", "the (V,) visible indices", total)?,
        pixels: memory::try_with_capacity("points", "the (V, 2) visible pixels", 2 * total)?,
    };
    for (indices, pixels, _) in chunks {
        out.indices.extend_from_slice(&indices);
        out.pixels.extend_from_slice(&pixels);
    }
    Ok(out)
}

/// The visible points of [`project_points`] only, as `(point, [row, col])` in ascending point
/// order, without the `(N, 2)` pixels and `(N,)` masks (the fusion's fast path).
pub(crate) fn visible_pixels(
    points: &[f64],
    camera: &Camera,
    depth: Option<&DepthTest<'_>>,
    border: usize,
) -> Result<Vec<(usize, [usize; 2])>> {
    // Per chunk: its visible points and whether its coordinates were finite.
    type Chunk = (Vec<(usize, [usize; 2])>, bool);
    check_projection(points, camera, depth)?;
    let chunks: Vec<Chunk> = parallel::install(|| {
        points
            .par_chunks(3 * CHUNK)
            .enumerate()
            .map(|(chunk, coords)| {
                let first = chunk * CHUNK;
                let mut seen = Vec::new();
                let finite =
                    project_chunk(coords, camera, depth, border, |start, block, visible| {
                        seen.extend(visible.iter().map(|&j| {
                            (
                                first + start + j,
                                [block.row[j] as usize, block.col[j] as usize],
                            )
                        }));
                    });
                (seen, finite)
            })
            .collect()
    });
    check_points_finite(chunks.iter().all(|(_, finite)| *finite), points)?;
    Ok(chunks.into_iter().flat_map(|(seen, _)| seen).collect())
}

/// [`visible_pixels`] of the points of `blocks`, skipping the blocks outside the camera's view
/// ([`PointBlocks::is_outside`]): the same pairs, in ascending original point order.
///
/// Errors: those of [`project_points`] for the camera and depth (the points were checked when
/// the blocks were built).
pub(crate) fn visible_pixels_in_blocks(
    blocks: &PointBlocks,
    camera: &Camera,
    depth: Option<&DepthTest<'_>>,
    border: usize,
) -> Result<Vec<(usize, [usize; 2])>> {
    check_projection(&blocks.coords, camera, depth)?;
    let per_block: Vec<Vec<(usize, [usize; 2])>> = parallel::install(|| {
        blocks
            .coords
            .par_chunks(3 * BLOCK_POINTS)
            .enumerate()
            .with_min_len(8)
            .map(|(b, coords)| {
                let mut seen = Vec::new();
                if blocks.is_outside(b, camera, border) {
                    return seen;
                }
                let ids = &blocks.ids[b * BLOCK_POINTS..];
                // One inner block of `project_chunk` (`BLOCK == BLOCK_POINTS`): `start` is 0.
                project_chunk(coords, camera, depth, border, |start, block, visible| {
                    seen.extend(visible.iter().map(|&j| {
                        let pixel = [block.row[j] as usize, block.col[j] as usize];
                        (ids[start + j], pixel)
                    }));
                });
                seen
            })
            .collect()
    });
    let mut seen = per_block.concat();
    radix_sort(&mut seen, |&(i, _)| i, blocks.num_points(), &mut Vec::new());
    Ok(seen)
}

/// The error for non-finite `points`, if any, after a projection whose pass saw only finite
/// camera coordinates when `finite`: checking there lets the common, valid case read the
/// points once. Otherwise (a non-finite point, or a finite one so large that its camera
/// coordinates overflow) the full scan decides, and locates the first bad value.
fn check_points_finite(finite: bool, points: &[f64]) -> Result<()> {
    if finite {
        return Ok(());
    }
    check_finite("points", points)
}

/// The checks of [`project_points`]; the number of points.
fn check_projection(
    points: &[f64],
    camera: &Camera,
    depth: Option<&DepthTest<'_>>,
) -> Result<usize> {
    // Finiteness of the points is checked by the projection pass itself (`project_chunk`).
    let n = rows_of("points", points.len(), 3)?;
    let [height, width] = camera.image_size;
    if let Some(test) = depth {
        if test.depth.len() != height * width {
            return Err(GeomError::shape(
                "depth",
                format!("({height}, {width}) (the image_size)"),
                format!("{} values", test.depth.len()),
            ));
        }
        match test.depth {
            Depth::Raw { scale, .. } => crate::error::check_positive("depth_scale", scale)?,
            Depth::Metres(values) => {
                // 0 marks a pixel without depth; anything else must be a real distance (a
                // negative or NaN pixel is a corrupt image, not "no depth").
                if let Some(i) = values.iter().position(|d| !(d.is_finite() && *d >= 0.0)) {
                    return Err(GeomError::value(
                        "depth",
                        format!(
                            "must be finite and >= 0 metres (0 = no depth), got {} at pixel \
                             (row {}, col {})",
                            values[i],
                            i / width,
                            i % width
                        ),
                    ));
                }
            }
        }
        for (name, value) in [
            ("relative_depth_tolerance", test.relative_tolerance),
            ("absolute_depth_tolerance", test.absolute_tolerance),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(GeomError::value(
                    name,
                    format!("must be finite and >= 0, got {value}"),
                ));
            }
        }
    }
    Ok(n)
}

/// Points per block of [`project_chunk`]: its arrays (five of 2 KiB, the flags) stay in L1.
/// [`PointBlocks`] cut the cloud into blocks of the same size.
const BLOCK: usize = BLOCK_POINTS;

/// Projects the points `coords` (`(n, 3)`) block by block: calls `visit(first, block, visible)`
/// for each block of up to [`BLOCK`] points starting at point `first`, with their camera `z` and
/// rounded pixels in `block` and the block indices of the visible points in ascending order.
/// Returns whether all camera coordinates were finite (if not, the caller checks the points;
/// see [`check_points_finite`]).
fn project_chunk(
    coords: &[f64],
    camera: &Camera,
    depth: Option<&DepthTest<'_>>,
    border: usize,
    mut visit: impl FnMut(usize, &Projected, &[usize]),
) -> bool {
    let width = camera.image_size[1];
    let mut block = Projected::default();
    let mut visible = [0_usize; BLOCK];
    let mut finite = true;
    for (index, coords) in coords.chunks(3 * BLOCK).enumerate() {
        let len = coords.len() / 3;
        // The arithmetic and the frustum test, branch-free and vectorised.
        finite &= crate::simd::project_block(coords, camera, border, &mut block);
        // The points inside the image, listed without a branch per point (whether a point is
        // inside is unpredictable), then the depth test of those only.
        let mut count = 0;
        for j in 0..len {
            visible[count] = j;
            count += usize::from(block.inside[j]);
        }
        if let Some(test) = depth {
            let mut kept = 0;
            for k in 0..count {
                let j = visible[k];
                let (z, pixel) = (
                    block.z[j],
                    block.row[j] as usize * width + block.col[j] as usize,
                );
                let passes = test.depth.at(pixel).is_some_and(|d| {
                    let difference = (z - d).abs();
                    difference <= test.relative_tolerance * d + test.absolute_tolerance
                });
                visible[kept] = j;
                kept += usize::from(passes);
            }
            count = kept;
        }
        visit(index * BLOCK, &block, &visible[..count]);
    }
    finite
}

/// One block's camera `z`, rounded pixel `(col, row)` and whether it lies in front of the
/// camera and inside the image minus the border, as separate arrays (so that the arithmetic
/// loop stores whole vectors).
pub(crate) struct Projected {
    x: [f64; BLOCK],
    y: [f64; BLOCK],
    z: [f64; BLOCK],
    col: [f64; BLOCK],
    row: [f64; BLOCK],
    inside: [bool; BLOCK],
}

impl Default for Projected {
    fn default() -> Self {
        Self {
            x: [0.0; BLOCK],
            y: [0.0; BLOCK],
            z: [0.0; BLOCK],
            col: [0.0; BLOCK],
            row: [0.0; BLOCK],
            inside: [false; BLOCK],
        }
    }
}

// Always inlined, so that in `crate::simd::project_block`'s AVX2 build the loops are compiled
// with AVX2. The tests
// use `&` on purpose: lazy `&&` would be a branch per point and stop the vectorisation.
#[allow(clippy::inline_always, clippy::needless_bitwise_bool)]
#[inline(always)]
pub(crate) fn project_block_portable(
    coords: &[f64],
    camera: &Camera,
    border: usize,
    out: &mut Projected,
) -> bool {
    let len = (coords.len() / 3).min(BLOCK);
    // World → camera, into separate x, y, z arrays (the interleaved input defeats the
    // vectoriser in one loop with the divisions).
    for (j, p) in coords.chunks_exact(3).take(len).enumerate() {
        let c = camera.to_camera([p[0], p[1], p[2]]);
        out.x[j] = c[0];
        out.y[j] = c[1];
        out.z[j] = c[2];
    }
    // Bounds as f64 half-open ranges on the rounded pixel; comparing in f64 first, since a
    // far-off point may round to a value outside the integers.
    let [height, width] = camera.image_size;
    let b = border as f64;
    let (max_col, max_row) = (width as f64 - b, height as f64 - b);
    let mut finite = true;
    for j in 0..len {
        let c = [out.x[j], out.y[j], out.z[j]];
        // A non-finite coordinate makes every camera coordinate non-finite (inf·0 is NaN); a
        // finite point only rarely overflows (the caller's full check then clears it).
        // Branch-free (`&`, not `&&`) so that the loop stays vectorised.
        finite &= c[0].is_finite() & c[1].is_finite() & c[2].is_finite();
        // Garbage (inf, NaN) where z <= 0; such points fail the test (NaN compares false).
        let [u, v] = camera.to_pixel(c);
        let (col, row) = (round_half_even(u), round_half_even(v));
        out.col[j] = col;
        out.row[j] = row;
        out.inside[j] = (c[2] > 0.0) & (col >= b) & (col < max_col) & (row >= b) & (row < max_row);
    }
    finite
}

/// `x` rounded to the nearest integer, halves to even (`f64::round_ties_even`, NumPy's
/// `np.round`), without a library call: the baseline x86-64 target has no rounding instruction
/// (SSE4.1), and `rint` was 15% of the projection's time.
///
/// Exact: for `|x| < 2⁵²`, `|x| + 2⁵²` lies in `[2⁵², 2⁵³)` where the `f64` spacing is 1, so the
/// addition rounds `|x|` to an integer in the current (default, nearest-even) rounding mode, and
/// subtracting `2⁵²` is exact (Sterbenz). `|x| ≥ 2⁵²`, infinities and NaN are returned as they
/// are (already integers, or not numbers). The sign is put back with `copysign` (−0.3 → −0.0).
#[inline]
fn round_half_even(x: f64) -> f64 {
    const TWO_52: f64 = 4_503_599_627_370_496.0;
    let magnitude = x.abs();
    // Computed unconditionally, then selected: a select, not a branch, so loops vectorise.
    let rounded = ((magnitude + TWO_52) - TWO_52).copysign(x);
    if magnitude < TWO_52 {
        rounded
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: [f64; 9] = [100.0, 0.0, 4.5, 0.0, 100.0, 3.5, 0.0, 0.0, 1.0];
    const EYE: [f64; 16] = [
        1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    ];

    #[test]
    fn rounding_matches_the_standard_library() {
        let mut cases = vec![
            0.0,
            -0.0,
            0.5,
            1.5,
            2.5,
            -0.5,
            -1.5,
            -2.5,
            0.499_999_999_999_999_94,
            4_503_599_627_370_495.5,
            4_503_599_627_370_496.0,
            9e15 + 0.5,
            1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MIN_POSITIVE,
        ];
        // Halves and their neighbours over a range of magnitudes, both signs.
        let mut x = 0.25_f64;
        while x < 1e17 {
            for y in [x, x + 0.5, f64::from_bits((x + 0.5).to_bits() + 1)] {
                cases.extend([y, -y, f64::from_bits(y.to_bits() - 1)]);
            }
            x *= 1.37;
        }
        for x in cases {
            let (got, want) = (round_half_even(x), x.round_ties_even());
            assert_eq!(got.to_bits(), want.to_bits(), "{x:e}");
        }
        assert!(round_half_even(f64::NAN).is_nan());
    }

    #[test]
    fn rejects_bad_cameras() {
        let mut k = K;
        k[0] = 0.0;
        assert!(Camera::new(&k, &EYE, [8, 10]).is_err());
        let mut m = EYE;
        m[10] = 0.0;
        assert!(Camera::new(&K, &m, [8, 10]).is_err());
        m = EYE;
        m[5] = f64::NAN;
        assert!(Camera::new(&K, &m, [8, 10]).is_err());
        assert!(Camera::new(&K, &EYE, [0, 10]).is_err());
    }

    #[test]
    fn non_finite_points_are_found_in_any_block_and_huge_finite_ones_pass() {
        let cam = Camera::new(&K, &EYE, [8, 10]).unwrap();
        // Three blocks and a partial one; a point in front of the camera everywhere.
        let n = 3 * BLOCK + 7;
        let mut points: Vec<f64> = (0..n).flat_map(|i| [0.0, 0.0, 1.0 + i as f64]).collect();
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            for flat in [2, 3 * BLOCK + 1, 3 * n - 1] {
                let mut p = points.clone();
                p[flat] = bad;
                let message = project_points(&p, &cam, None, 0).unwrap_err().to_string();
                assert!(message.contains(&format!("flat index {flat}")), "{message}");
                assert!(visible_pixels(&p, &cam, None, 0).is_err());
            }
        }
        // Finite, but the camera coordinates overflow: not an error, and not visible.
        points[3 * (2 * BLOCK)] = 1e308;
        points[3 * (2 * BLOCK) + 2] = 1e308;
        let m = [
            1e10, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let wide = Camera::new(&K, &m, [8, 10]).unwrap();
        let p = project_points(&points, &wide, None, 0).unwrap();
        assert!(!p.visible[2 * BLOCK]);
        assert!(visible_pixels(&points, &wide, None, 0).is_ok());
    }

    #[test]
    fn culled_projection_keeps_exactly_the_visible_points() {
        // 20k points: a floor and walls of a 6 × 5 × 3 m room plus small clusters, in random
        // order; cameras inside and outside the room in random directions, with and without
        // depth, several borders. Culling must skip blocks and change nothing.
        let mut next = crate::test_rng::unit(0x853c_49e6_748f_ea9b);
        let mut points = Vec::new();
        for i in 0..20_000 {
            let (u, v) = (next(), next());
            let p = match i % 4 {
                0 => [6.0 * u, 5.0 * v, 0.0],
                1 => [0.0, 5.0 * u, 3.0 * v],
                2 => [6.0 * u, 5.0, 3.0 * v],
                _ => [
                    1.0 + 0.2 * u + 3.0 * next(),
                    2.0 + 0.2 * v,
                    0.5 + 0.2 * next(),
                ],
            };
            points.extend_from_slice(&p);
        }
        let blocks = PointBlocks::new(&points).unwrap();
        let k = [290.0, 0.0, 159.5, 0.0, 290.0, 119.5, 0.0, 0.0, 1.0];
        let size = [240, 320];
        let depth: Vec<f32> = (0..size[0] * size[1])
            .map(|i| 0.5 + (i % 977) as f32 / 200.0)
            .collect();
        let test = DepthTest {
            depth: Depth::Metres(&depth),
            relative_tolerance: 0.25,
            absolute_tolerance: 0.0,
        };
        let mut skipped = 0;
        for view in 0..60 {
            // A camera at a random place looking in a random direction (rotation from angles).
            let (a, b, c) = (6.3 * next(), 6.3 * next(), 6.3 * next());
            let (sa, ca) = f64::sin_cos(a);
            let (sb, cb) = f64::sin_cos(b);
            let (sc, cc) = f64::sin_cos(c);
            let r = [
                [cb * cc, -cb * sc, sb],
                [sa * sb * cc + ca * sc, -sa * sb * sc + ca * cc, -sa * cb],
                [-ca * sb * cc + sa * sc, ca * sb * sc + sa * cc, ca * cb],
            ];
            let eye = [8.0 * next() - 1.0, 7.0 * next() - 1.0, 4.0 * next() - 0.5];
            let t = [0, 1, 2].map(|i| -(0..3).map(|j| r[i][j] * eye[j]).sum::<f64>());
            let m = [
                r[0][0], r[0][1], r[0][2], t[0], r[1][0], r[1][1], r[1][2], t[1], r[2][0], r[2][1],
                r[2][2], t[2], 0.0, 0.0, 0.0, 1.0,
            ];
            let cam = Camera::new(&k, &m, size).unwrap();
            let border = view % 3 * 5;
            let depth = (view % 2 == 0).then_some(&test);
            let plain = visible_pixels(&points, &cam, depth, border).unwrap();
            let culled = visible_pixels_in_blocks(&blocks, &cam, depth, border).unwrap();
            assert_eq!(plain, culled, "view {view}");
            skipped += (0..blocks.num_blocks())
                .filter(|&b| blocks.is_outside(b, &cam, border))
                .count();
        }
        assert!(skipped > 60 * blocks.num_blocks() / 4, "{skipped}");
    }

    #[test]
    fn ray_inverts_projection() {
        let m = [
            0.0, -1.0, 0.0, 0.3, 1.0, 0.0, 0.0, -0.2, 0.0, 0.0, 1.0, 1.5, 0.0, 0.0, 0.0, 1.0,
        ];
        let cam = Camera::new(&K, &m, [8, 10]).unwrap();
        let (o, d) = cam.ray(2.25, 6.0);
        let t = 3.0;
        let c = cam.to_camera([o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]);
        assert!((c[2] - t).abs() < 1e-12);
        let [u, v] = cam.to_pixel(c);
        assert!((u - 2.25).abs() < 1e-9 && (v - 6.0).abs() < 1e-9);
    }

    #[test]
    fn depth_test_and_invalid_pixels() {
        let cam = Camera::new(&K, &EYE, [8, 10]).unwrap();
        // Both points land on pixel (3, 4) (u = 4.5 - 0.5 ≈ 4, v = 3.5 - 0.5 = 3).
        let points = [-0.01, -0.01, 2.0, -0.02, -0.02, 4.0];
        let mut depth = vec![0_u16; 80];
        depth[3 * 10 + 4] = 2000;
        let test = |values: &[u16]| {
            let t = DepthTest {
                depth: Depth::Raw {
                    values,
                    scale: 1000.0,
                },
                relative_tolerance: 0.25,
                absolute_tolerance: 0.0,
            };
            project_points(&points, &cam, Some(&t), 0).unwrap()
        };
        let p = test(&depth);
        assert_eq!(p.visible, vec![true, false]);
        assert_eq!(&p.pixels[..2], &[3, 4]);
        depth[3 * 10 + 4] = 0;
        let p = test(&depth);
        assert_eq!(p.visible, vec![false, false]);
    }
}
