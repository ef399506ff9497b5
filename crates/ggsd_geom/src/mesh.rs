//! Depth rendering of triangle meshes by ray casting (parry3d's `TriMesh` and its BVH).
//!
//! Entry points: [`MeshRaycaster::new`] (builds the BVH once),
//! [`MeshRaycaster::render_depth`] (one pinhole view; rows in parallel) and
//! [`MeshRaycaster::cast_rays`] (arbitrary rays, e.g. a spinning LiDAR's beams; in parallel).
//! Used to make depth images for scenes that have a mesh but no depth frames, and by the
//! synthetic data generators, which also need the hit triangle of each pixel or LiDAR return to
//! look colours and labels up.
//!
//! The ray of pixel `(row, col)` goes through its centre, the continuous pixel `(u, v) = (col,
//! row)` of [`crate::Camera`]'s convention, so a rendered surface point projects back exactly onto
//! the pixel that saw it. Triangles are two-sided.

use parry3d::query::Ray;
use parry3d::shape::{CompositeShapeRef, TriMesh};
use rayon::prelude::*;

use crate::camera::Camera;
use crate::error::{check_finite, rows_of, GeomError, Result};
use crate::types::{Point, Real, Vector};
use crate::{memory, parallel};

/// A triangle mesh ready for ray casting.
#[derive(Clone)]
pub struct MeshRaycaster {
    mesh: TriMesh,
}

impl std::fmt::Debug for MeshRaycaster {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshRaycaster")
            .field("vertices", &self.mesh.vertices().len())
            .field("triangles", &self.mesh.indices().len())
            .finish()
    }
}

/// A rendered depth image and the triangle seen at each pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthRender {
    /// `(H, W)` row-major camera depth `z` in metres; 0 where the ray hits nothing.
    pub depth: Vec<f32>,
    /// `(H, W)` row-major index of the hit triangle in `faces`; -1 where the ray hits nothing.
    pub triangle_ids: Vec<i64>,
}

/// The first surface hit along each of a batch of rays.
#[derive(Debug, Clone, PartialEq)]
pub struct RayHits {
    /// `(N,)` time of impact `t` of the hit `origin + t · direction` (metres for unit
    /// directions); `f32::INFINITY` where the ray hits nothing within `max_distance`.
    pub distances: Vec<f32>,
    /// `(N,)` index of the hit triangle in `faces`; -1 where the ray hits nothing.
    pub triangle_ids: Vec<i64>,
}

/// Rays per parallel task: large enough to amortise scheduling, small enough to balance.
const RAY_CHUNK: usize = 1024;

/// Largest `|coordinate|` of a vertex or ray origin: the ray-triangle test forms products of
/// two coordinate differences (edge cross products), which must stay finite in `f32`:
/// `(2·L)² · 3 ≤ f32::MAX` with room to spare. Beyond it the test silently misses (a triangle of
/// half-width 1e20 was never hit); such inputs are refused instead.
pub const MAX_COORDINATE: f32 = 1e18;

/// Checks that every value of `values` (finite) has `|v| ≤ MAX_COORDINATE`.
fn check_magnitude(name: &'static str, values: &[f32]) -> Result<()> {
    match values.iter().position(|v| v.abs() > MAX_COORDINATE) {
        None => Ok(()),
        Some(i) => Err(GeomError::value(
            name,
            format!(
                "must have |values| <= {MAX_COORDINATE:e} (float32 ray casting squares them), \
                 got {} at row {}",
                values[i],
                i / 3
            ),
        )),
    }
}

impl MeshRaycaster {
    /// Builds the ray-casting structure of a mesh: `vertices` `(V, 3)` row-major metres,
    /// `faces` `(F, 3)` row-major vertex indices (F ≥ 1).
    ///
    /// ```
    /// // A 2 × 2 m square at z = 3 in front of an identity camera.
    /// let v = [-1.0, -1.0, 3.0, 1.0, -1.0, 3.0, 1.0, 1.0, 3.0, -1.0, 1.0, 3.0];
    /// let mesh = ggsd_geom::MeshRaycaster::new(&v, &[0, 1, 2, 0, 2, 3]).unwrap();
    /// let k = [10.0, 0.0, 2.0, 0.0, 10.0, 2.0, 0.0, 0.0, 1.0];
    /// let eye = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    /// let cam = ggsd_geom::Camera::new(&k, &eye, [5, 5]).unwrap();
    /// let r = mesh.render_depth(&cam).unwrap();
    /// assert!(r.depth.iter().all(|&d| (d - 3.0).abs() < 1e-5));
    /// assert!(r.triangle_ids.iter().all(|&t| t == 0 || t == 1));
    /// ```
    pub fn new(vertices: &[f32], faces: &[i64]) -> Result<Self> {
        let nv = rows_of("vertices", vertices.len(), 3)?;
        let nf = rows_of("faces", faces.len(), 3)?;
        check_finite("vertices", vertices)?;
        check_magnitude("vertices", vertices)?;
        if nf == 0 {
            return Err(GeomError::value(
                "faces",
                "must contain at least one triangle",
            ));
        }
        if nv > u32::MAX as usize || nf > u32::MAX as usize {
            return Err(GeomError::value(
                "vertices",
                "more than 2^32 vertices or faces",
            ));
        }
        if let Some(i) = faces.iter().position(|&f| f < 0 || f as usize >= nv) {
            return Err(GeomError::value(
                "faces",
                format!(
                    "vertex indices must be in 0..{nv}, got {} at row {}",
                    faces[i],
                    i / 3
                ),
            ));
        }
        let points: Vec<Point> = vertices
            .chunks_exact(3)
            .map(|p| Point::new(p[0], p[1], p[2]))
            .collect();
        let indices: Vec<[u32; 3]> = faces
            .chunks_exact(3)
            .map(|f| [f[0] as u32, f[1] as u32, f[2] as u32])
            .collect();
        let mesh = TriMesh::new(points, indices)
            .map_err(|e| GeomError::value("faces", format!("cannot build a mesh: {e}")))?;
        Ok(Self { mesh })
    }

    /// Number of triangles.
    #[must_use]
    pub fn num_triangles(&self) -> usize {
        self.mesh.indices().len()
    }

    /// Renders the depth image `camera.image_size` seen by `camera`: per pixel the camera `z` of
    /// the nearest surface along the pixel-centre ray (0 = no hit) and that triangle's index.
    ///
    /// Errors: [`GeomError::Memory`] when the `(H, W)` images cannot be allocated.
    pub fn render_depth(&self, camera: &Camera) -> Result<DepthRender> {
        let [height, width] = camera.image_size;
        let inv = camera.rotation_inverse();
        // Saturated: an overflowing size fails the allocation below, as it must.
        let pixels = height.saturating_mul(width);
        let mut depth = memory::try_filled("image_size", "the (H, W) depth image", pixels, 0.0)?;
        let mut triangle_ids =
            memory::try_filled("image_size", "the (H, W) triangle ids", pixels, -1_i64)?;
        let center = camera.center();
        let origin = Point::new(center[0] as Real, center[1] as Real, center[2] as Real);
        parallel::install(|| {
            depth
                .par_chunks_mut(width)
                .zip(triangle_ids.par_chunks_mut(width))
                .enumerate()
                .for_each(|(row, (depth_row, id_row))| {
                    let y = (row as f64 - camera.cy) / camera.fy;
                    for col in 0..width {
                        let x = (col as f64 - camera.cx - camera.skew * y) / camera.fx;
                        // Camera ray (x, y, 1) in world axes: its time of impact is the depth z.
                        let d = [
                            inv[0] * x + inv[1] * y + inv[2],
                            inv[3] * x + inv[4] * y + inv[5],
                            inv[6] * x + inv[7] * y + inv[8],
                        ];
                        let dir = Vector::new(d[0] as Real, d[1] as Real, d[2] as Real);
                        let ray = Ray::new(origin, dir);
                        // The BVH traversal without normals: time of impact and triangle index.
                        if let Some((face, toi)) =
                            CompositeShapeRef(&self.mesh).cast_local_ray(&ray, Real::MAX, true)
                        {
                            depth_row[col] = toi;
                            id_row[col] = i64::from(face);
                        }
                    }
                });
        });
        Ok(DepthRender {
            depth,
            triangle_ids,
        })
    }

    /// Casts `N` rays and returns the first surface each one hits: `origins` and `directions`
    /// `(N, 3)` row-major (metres; directions need not be unit, `t` is in their units), and
    /// `max_distance` > 0 the largest time of impact kept (`f32::INFINITY` for no limit).
    ///
    /// Each direction is normalised in `f64` before the cast and the unit distance divided by
    /// its norm afterwards, so any finite non-zero direction works (a norm of 1e-7 or 1e38
    /// gives the same hits as a unit one); origins, like vertices, must stay within
    /// [`MAX_COORDINATE`].
    ///
    /// Results do not depend on the thread count (each ray is independent).
    ///
    /// ```
    /// let v = [-1.0, -1.0, 3.0, 1.0, -1.0, 3.0, 1.0, 1.0, 3.0, -1.0, 1.0, 3.0];
    /// let mesh = ggsd_geom::MeshRaycaster::new(&v, &[0, 1, 2, 0, 2, 3]).unwrap();
    /// let origins = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    /// let directions = [0.0, 0.0, 1.0, 0.0, 0.0, -1.0]; // towards the square, and away
    /// let hits = mesh.cast_rays(&origins, &directions, f32::INFINITY).unwrap();
    /// assert!((hits.distances[0] - 3.0).abs() < 1e-6);
    /// assert!(hits.distances[1].is_infinite() && hits.triangle_ids[1] == -1);
    /// ```
    ///
    /// # Errors
    /// [`GeomError::Shape`] when `origins` and `directions` are not `(N, 3)` of the same `N`;
    /// [`GeomError::Value`] for non-finite values, a zero direction or `max_distance` ≤ 0.
    pub fn cast_rays(
        &self,
        origins: &[f32],
        directions: &[f32],
        max_distance: Real,
    ) -> Result<RayHits> {
        let n = rows_of("origins", origins.len(), 3)?;
        let nd = rows_of("directions", directions.len(), 3)?;
        if nd != n {
            return Err(GeomError::shape(
                "directions",
                format!("({n}, 3) like origins"),
                format!("({nd}, 3)"),
            ));
        }
        check_finite("origins", origins)?;
        check_magnitude("origins", origins)?;
        check_finite("directions", directions)?;
        if let Some(i) = directions
            .chunks_exact(3)
            .position(|d| d.iter().all(|&x| x == 0.0))
        {
            return Err(GeomError::value(
                "directions",
                format!("must be non-zero, got (0, 0, 0) at row {i}"),
            ));
        }
        // NaN and values <= 0 are rejected; +inf is allowed (no limit).
        if max_distance.is_nan() || max_distance <= 0.0 {
            return Err(GeomError::value(
                "max_distance",
                format!("must be > 0, got {max_distance}"),
            ));
        }
        let mut distances = memory::try_filled("origins", "the (N,) distances", n, Real::INFINITY)?;
        let mut triangle_ids = memory::try_filled("origins", "the (N,) triangle ids", n, -1_i64)?;
        let shape = CompositeShapeRef(&self.mesh);
        parallel::install(|| {
            distances
                .par_chunks_mut(RAY_CHUNK)
                .zip(triangle_ids.par_chunks_mut(RAY_CHUNK))
                .enumerate()
                .for_each(|(chunk, (dist_out, id_out))| {
                    let start = chunk * RAY_CHUNK;
                    for (k, (dist, id)) in dist_out.iter_mut().zip(id_out.iter_mut()).enumerate() {
                        let o = &origins[3 * (start + k)..3 * (start + k) + 3];
                        let d = &directions[3 * (start + k)..3 * (start + k) + 3];
                        // In f64: the squares of an f32 direction may overflow or underflow
                        // f32, never f64. The unit ray's distance `s` is `t·‖d‖`.
                        let wide = [0, 1, 2].map(|a| f64::from(d[a]));
                        let norm = wide.iter().map(|x| x * x).sum::<f64>().sqrt();
                        let unit = wide.map(|x| (x / norm) as Real);
                        // (Beyond f32's range the cast gives inf: no limit, as asked.)
                        let limit = (f64::from(max_distance) * norm) as Real;
                        let ray = Ray::new(
                            Point::new(o[0], o[1], o[2]),
                            Vector::new(unit[0], unit[1], unit[2]),
                        );
                        if let Some((face, toi)) = shape.cast_local_ray(&ray, limit, true) {
                            *dist = (f64::from(toi) / norm) as Real;
                            *id = i64::from(face);
                        }
                    }
                });
        });
        Ok(RayHits {
            distances,
            triangle_ids,
        })
    }
}
