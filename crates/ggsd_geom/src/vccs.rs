//! VCCS supervoxels (Papon et al., CVPR 2013) as PCL's `SupervoxelClustering` runs them, with
//! every point labelled.
//!
//! Entry point: [`supervoxels`] (VCCS; the Python `ggsd.geom.supervoxels` returns the same
//! [`Supervoxels`], `ggsd.geom.vccs` only their ids). The steps, and where ggsd departs from PCL 1.13 (on purpose):
//! 1. **Voxels.** The cloud is voxelized at `voxel_size` ([`crate::voxelize`]); a voxel carries
//!    the mean position and colour of its points and a normal: the sign-aligned mean of the given
//!    point normals, or, none given, one estimated on the voxel centroids as PCL does (not on
//!    the raw points): the PCA normal (closed-form 3×3 eigenvector, as PCL's `eigen33`) of the
//!    voxel's 2-ring in the 26-neighbour adjacency of step 2 — the voxel, its occupied
//!    26-neighbours and theirs, counted with multiplicity as PCL's `computeVoxelData` collects
//!    them — summed from per-voxel 1-ring moments, with no neighbour search. Voxels whose 2-ring
//!    defines no plane (isolated voxels, fewer than 3 or collinear ones: common at 2 cm on
//!    sparse scans) take the PCA normal of the centroids within `3 · voxel_size` (at most 30,
//!    as [`crate::estimate_normals`] computes it). With an explicit `normal_radius`, every
//!    voxel takes the PCA normal of the centroids within that radius instead.
//! 2. **Adjacency.** 26-neighbourhood of the voxel grid (PCL), or, with `adjacency_radius`, the
//!    voxels whose centroids are closer than that radius (bridges the gaps of sparse scans; the
//!    normals still use the 26-neighbour 2-ring). PCL deletes voxels without neighbours; ggsd
//!    keeps them (step 5).
//! 3. **Seeds.** PCL's `selectInitialSupervoxelSeeds`: the voxel centroids are binned on a
//!    `seed_spacing` lattice that has a corner at the centroid of the first voxel in Morton
//!    order (PCL's seed octree is built around the first centroid it receives, the first leaf
//!    of its voxel octree, and only grows by whole cells; ggsd orders the voxel coordinates
//!    relative to their minimum); per occupied cell the voxel nearest the cell's centre (it may
//!    lie in a neighbouring cell; a voxel picked twice seeds once) is a candidate, kept when
//!    more than `0.05 · π (seed_spacing/2)² / voxel_size²` voxels lie within `seed_spacing / 2`
//!    of it (1/20 of a planar slice through the search sphere). If no candidate passes (a tiny
//!    cloud), all candidates are kept. The lattice's placement matters: a wall through the
//!    first voxel lies on a lattice plane and seeds on both sides of it, as in PCL.
//! 4. **Flow-constrained expansion.** `⌊1.8 · seed_spacing / voxel_size⌋ − 1` iterations at most
//!    (PCL's depth; 17 at 5 cm voxels, 44 at 2 cm), stopping early when nothing changes. In each,
//!    every voxel adjacent to a voxel that changed label in the previous iteration may join the
//!    supervoxel of an adjacent voxel whose centroid is closer than its own, by
//!    `D = w_n·(1 − |n·n_c|) + w_c·‖rgb − rgb_c‖ + w_s·‖xyz − xyz_c‖ / seed_spacing`
//!    (PCL's distance; colours in `[0, 1]`, so `‖Δrgb‖` is PCL's `‖Δrgb‖/255`), and only within
//!    `search_radius` of that centroid (the supplement's search sphere; PCL 1.13's `expand`
//!    has none). Unlike PCL, which lets supervoxels claim voxels one after another (and lets
//!    any neighbour take a seed voxel, whose claim distance it never sets), all voxels decide
//!    at once from the previous labels (a Jacobi step), so the result is deterministic and the
//!    decisions run in parallel. Centroids are recomputed after every iteration. Seeds are not
//!    moved between iterations: PCL's `extract` does not reseed either (`reseedSupervoxels`
//!    belongs to the optional `refineSupervoxels`).
//! 5. **Every voxel labelled.** At the paper's 2 cm most voxels of a real scan have no occupied
//!    26-neighbour, so the expansion cannot reach them. Voxels left unlabelled are attached in
//!    rings over the radius graph of the voxel centroids (`normal_radius`, default 3 voxels,
//!    bridging the gaps of sparse scans): each ring, every unlabelled voxel with labelled voxels
//!    within that radius joins the one of their supervoxels with the smallest `D` (all at once,
//!    deterministic). Voxels no chain of such links reaches (far fragments) join the supervoxel
//!    of the nearest labelled voxel. [`Supervoxels::num_attached`] counts them all.
//!
//! Ids are numbered `0..K-1` in the order of their first point.

use parry3d::na::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::error::{check_finite, check_positive, rows_of, GeomError, Result};
use crate::grid::Grid;
use crate::normals::{
    canonical, dist2, normals_of_rows, normals_with_grid, smallest_eigenvector_direct,
    GRID_CELLS_PER_RADIUS,
};
use crate::parallel::{self, CHUNK};

/// No supervoxel.
const NONE: u32 = u32::MAX;
/// Voxel columns per parallel chunk of the adjacency sweep (a few thousand voxels on a room
/// scan; fixed, like [`CHUNK`]).
const COLUMNS_PER_CHUNK: usize = 1024;
/// Neighbours kept for the voxel normals (Open3D's default `max_nn`).
const NORMAL_NEIGHBORS: usize = 30;

/// Parameters of [`supervoxels`]; [`Default`] gives the paper's (supplement: 2 cm voxels, 50 cm seeds,
/// `w_c` 0.2, `w_s` 0.4, `w_n` 1.0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VccsParams {
    /// Voxel edge in metres.
    pub voxel_size: f32,
    /// Seed grid spacing in metres (PCL's seed resolution).
    pub seed_spacing: f32,
    /// A supervoxel claims voxels only within this many metres of its centroid.
    pub search_radius: f32,
    /// Weight of the colour distance.
    pub w_color: f32,
    /// Weight of the spatial distance (normalised by `seed_spacing`).
    pub w_spatial: f32,
    /// Weight of the normal distance `1 − |n₁·n₂|`.
    pub w_normal: f32,
    /// When no normals are given: `None` estimates voxel normals on the 2-ring of the
    /// 26-neighbour adjacency (PCL; the centroids within `3 · voxel_size` where that 2-ring
    /// defines no plane); `Some(r)` on the voxel centroids within `r` metres. Also the link
    /// radius of step 5 (`None`: `3 · voxel_size`).
    pub normal_radius: Option<f32>,
    /// `None`: the 26-neighbourhood of the voxel grid (PCL). `Some(r)`: voxels whose centroids
    /// are closer than `r` metres are adjacent, which lets supervoxels grow across the gaps of
    /// sparse scans (at 2 cm voxels most voxels of a ScanNet mesh have no occupied
    /// 26-neighbour); `3 · voxel_size` is a good value there.
    pub adjacency_radius: Option<f32>,
}

impl Default for VccsParams {
    fn default() -> Self {
        Self {
            voxel_size: 0.02,
            seed_spacing: 0.5,
            search_radius: 0.5,
            w_color: 0.2,
            w_spatial: 0.4,
            w_normal: 1.0,
            normal_radius: None,
            adjacency_radius: None,
        }
    }
}

/// The result of [`supervoxels`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Supervoxels {
    /// `(N,)` supervoxel id of every input point, `0..num_superpoints`.
    pub superpoint_ids: Vec<i64>,
    /// Number of supervoxels K.
    pub num_superpoints: usize,
    /// Number of occupied voxels.
    pub num_voxels: usize,
    /// Seeds that passed the density filter.
    pub num_seeds: usize,
    /// Voxels the expansion did not reach, labelled by step 5.
    pub num_attached: usize,
    /// Expansion iterations run.
    pub iterations: usize,
}

#[derive(Debug, Clone, Copy, Default)]
struct Feature {
    xyz: Vector3<f32>,
    rgb: Vector3<f32>,
    normal: Vector3<f32>,
}

/// Running sums of a supervoxel's members (`f64` so that adding and removing members many
/// times does not drift).
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    xyz: Vector3<f64>,
    rgb: Vector3<f64>,
    normal: Vector3<f64>,
    count: u32,
}

fn check_params(params: &VccsParams) -> Result<()> {
    check_positive("voxel_size", params.voxel_size.into())?;
    check_positive("seed_spacing", params.seed_spacing.into())?;
    check_positive("search_radius", params.search_radius.into())?;
    if let Some(r) = params.normal_radius {
        check_positive("normal_radius", r.into())?;
    }
    if let Some(r) = params.adjacency_radius {
        check_positive("adjacency_radius", r.into())?;
    }
    for (name, w) in [
        ("w_color", params.w_color),
        ("w_spatial", params.w_spatial),
        ("w_normal", params.w_normal),
    ] {
        if !(w.is_finite() && w >= 0.0) {
            return Err(GeomError::value(
                name,
                format!("must be finite and >= 0, got {w}"),
            ));
        }
    }
    Ok(())
}

fn check_same_rows(name: &'static str, values: &[f32], n: usize) -> Result<()> {
    let rows = rows_of(name, values.len(), 3)?;
    if rows != n {
        return Err(GeomError::shape(
            name,
            format!("({n}, 3) like points"),
            format!("({rows}, 3)"),
        ));
    }
    check_finite(name, values)
}

/// Supervoxels of `points` (`(N, 3)` row-major, metres) with `colors` (`(N, 3)`, RGB in
/// `[0, 1]`) and optional unit `normals` (`(N, 3)`, sign irrelevant). Every point gets an id.
///
/// Errors: empty input, mismatched lengths, non-finite values, colours outside `[0, 1]`,
/// non-positive sizes or negative weights.
pub fn supervoxels(
    points: &[f32],
    colors: &[f32],
    normals: Option<&[f32]>,
    params: &VccsParams,
) -> Result<Supervoxels> {
    let n = rows_of("points", points.len(), 3)?;
    if n == 0 {
        return Err(GeomError::value("points", "must not be empty"));
    }
    check_finite("points", points)?;
    check_same_rows("colors", colors, n)?;
    if let Some(i) = colors.iter().position(|c| !(0.0..=1.0).contains(c)) {
        return Err(GeomError::value(
            "colors",
            format!("must be in [0, 1], got {} at flat index {i}", colors[i]),
        ));
    }
    if let Some(normals) = normals {
        check_same_rows("normals", normals, n)?;
    }
    check_params(params)?;

    let mut voxels = VoxelData::new(points, colors, normals, params)?;
    let m = voxels.features.len();
    let link_radius = params.normal_radius.unwrap_or(3.0 * params.voxel_size);
    let mut link_grid = LazyGrid::new(f64::from(link_radius));
    // The 26-neighbour adjacency, when the normals or the expansion need it.
    let mut grid_adjacency = None;
    if normals.is_none() {
        if let Some(radius) = params.normal_radius {
            voxels.radius_normals(link_grid.get(&voxels.centroids)?, radius);
        } else {
            let adjacency = Adjacency::new(&voxels.coords);
            voxels.ring_normals(&adjacency, &mut link_grid, link_radius)?;
            grid_adjacency = Some(adjacency);
        }
    }
    let adjacency = match (params.adjacency_radius, grid_adjacency) {
        (Some(radius), _) => Adjacency::within(&voxels.centroids, radius.into())?,
        (None, Some(adjacency)) => adjacency,
        (None, None) => Adjacency::new(&voxels.coords),
    };
    let seeds = select_seeds(&voxels, params)?;
    let mut state = Expansion::new(&voxels.features, &seeds, params);
    let iterations = state.run(&adjacency);
    let num_attached =
        attach_unreached(&mut state, &voxels.centroids, &mut link_grid, link_radius)?;
    let labels = state.labels;

    // Compact ids in the order of the first point.
    let mut remap = vec![NONE; seeds.len()];
    let mut next = 0u32;
    let superpoint_ids = voxels
        .inverse
        .iter()
        .map(|&v| {
            let l = labels[v as usize] as usize;
            if remap[l] == NONE {
                remap[l] = next;
                next += 1;
            }
            i64::from(remap[l])
        })
        .collect();
    Ok(Supervoxels {
        superpoint_ids,
        num_superpoints: next as usize,
        num_voxels: m,
        num_seeds: seeds.len(),
        num_attached,
        iterations,
    })
}

/// Voxel features and grid coordinates.
struct VoxelData {
    features: Vec<Feature>,
    /// `(M,)` voxel grid coordinates `[x, y, z]`, sorted lexicographically.
    coords: Vec<[i32; 3]>,
    /// `(N,)` voxel row of every point.
    inverse: Vec<i64>,
    /// `(M, 3)` voxel centroids, row-major (for the neighbour grids).
    centroids: Vec<f32>,
}

impl VoxelData {
    fn new(
        points: &[f32],
        colors: &[f32],
        normals: Option<&[f32]>,
        params: &VccsParams,
    ) -> Result<Self> {
        let v = crate::voxelize(points, params.voxel_size.into(), None)?;
        let m = v.counts.len();
        let mut sums = vec![Sums::default(); m];
        for (i, &row) in v.inverse.iter().enumerate() {
            let s = &mut sums[row as usize];
            let at = |a: &[f32]| Vector3::new(a[3 * i], a[3 * i + 1], a[3 * i + 2]).map(f64::from);
            s.xyz += at(points);
            s.rgb += at(colors);
            if let Some(normals) = normals {
                // Normals are unoriented: align each with the voxel's running sum before adding.
                let nv = at(normals);
                s.normal += if s.normal.dot(&nv) < 0.0 { -nv } else { nv };
            }
            s.count += 1;
        }
        let features: Vec<Feature> = sums
            .iter()
            .map(|s| {
                let c = f64::from(s.count);
                let normal = s.normal.try_normalize(1e-12).unwrap_or(Vector3::z());
                Feature {
                    xyz: (s.xyz / c).map(|x| x as f32),
                    rgb: (s.rgb / c).map(|x| x as f32),
                    normal: normal.map(|x| x as f32),
                }
            })
            .collect();
        let centroids: Vec<f32> = features
            .iter()
            .flat_map(|f| [f.xyz[0], f.xyz[1], f.xyz[2]])
            .collect();
        let coords = v
            .batch_coords
            .chunks_exact(4)
            .map(|r| [r[1], r[2], r[3]])
            .collect();
        Ok(Self {
            features,
            coords,
            inverse: v.inverse,
            centroids,
        })
    }

    /// Step 1's voxel normals when no point normals are given and `normal_radius` is: the PCA
    /// normal of the centroids within `radius` (at most [`NORMAL_NEIGHBORS`]; `grid` over the
    /// centroids at that radius), for every voxel.
    fn radius_normals(&mut self, grid: &Grid, radius: f32) {
        let estimated = normals_with_grid(&self.centroids, grid, radius, NORMAL_NEIGHBORS);
        for (f, n) in self.features.iter_mut().zip(estimated.chunks_exact(3)) {
            f.normal = Vector3::new(n[0], n[1], n[2]);
        }
    }

    /// Step 1's voxel normals when neither normals nor `normal_radius` are given: PCA over the
    /// 2-ring of the 26-neighbour `adjacency` ([`ring_normals`], PCL's neighbourhood), and for
    /// the voxels whose 2-ring defines no plane, over the centroids within `link_radius`.
    fn ring_normals(
        &mut self,
        adjacency: &Adjacency,
        link_grid: &mut LazyGrid,
        link_radius: f32,
    ) -> Result<()> {
        let ring = ring_normals(&self.centroids, adjacency);
        let mut undefined = Vec::new();
        for (v, (f, n)) in self.features.iter_mut().zip(&ring).enumerate() {
            match n {
                Some(n) => f.normal = Vector3::new(n[0], n[1], n[2]),
                None => undefined.push(v as u32),
            }
        }
        if !undefined.is_empty() {
            let grid = link_grid.get(&self.centroids)?;
            let estimated = normals_of_rows(
                &self.centroids,
                grid,
                &undefined,
                link_radius,
                NORMAL_NEIGHBORS,
            );
            for (&v, n) in undefined.iter().zip(estimated) {
                self.features[v as usize].normal = Vector3::new(n[0], n[1], n[2]);
            }
        }
        Ok(())
    }
}

/// The neighbour grid over the voxel centroids at the link radius, built on first use (the
/// normal fallback and step 5 share it; a dense cloud may need neither).
struct LazyGrid {
    radius: f64,
    grid: Option<Grid>,
}

impl LazyGrid {
    fn new(radius: f64) -> Self {
        Self { radius, grid: None }
    }

    fn get(&mut self, centroids: &[f32]) -> Result<&Grid> {
        if self.grid.is_none() {
            self.grid = Some(Grid::new(
                "points",
                centroids,
                GRID_CELLS_PER_RADIUS * self.radius,
            )?);
        }
        Ok(self.grid.as_ref().unwrap_or_else(|| unreachable!()))
    }
}

/// Second moments `[n, Σx, Σy, Σz, Σxx, Σxy, Σxz, Σyy, Σyz, Σzz]` of voxel centroids, relative
/// to an anchor centroid (`f64`: the covariance is their difference, see [`plane_normal`]).
type Moments = [f64; 10];

#[inline]
fn moments_of(p: &[f32], anchor: &[f64; 3]) -> Moments {
    let x = f64::from(p[0]) - anchor[0];
    let y = f64::from(p[1]) - anchor[1];
    let z = f64::from(p[2]) - anchor[2];
    [1.0, x, y, z, x * x, x * y, x * z, y * y, y * z, z * z]
}

#[inline]
fn add_moments(total: &mut Moments, other: &Moments) {
    for (t, o) in total.iter_mut().zip(other) {
        *t += o;
    }
}

/// PCL's voxel normals: for every voxel, the PCA normal (canonical sign, closed-form
/// eigenvector) of the multiset made of the voxel, its neighbours and their neighbours, counted
/// with multiplicity as PCL's `SupervoxelClustering::computeVoxelData` collects them (so nearer
/// voxels weigh more). The moments of each voxel's 1-ring are summed once and reused by every
/// voxel that has it in its 2-ring: two passes over the adjacency instead of a radius search.
/// `None` where the multiset defines no plane (fewer than 3 voxels, collinear ones).
fn ring_normals(centroids: &[f32], adjacency: &Adjacency) -> Vec<Option<[f32; 3]>> {
    let m = centroids.len() / 3;
    if m == 0 {
        return Vec::new();
    }
    let anchor = [0, 1, 2].map(|a| f64::from(centroids[a]));
    let own = |v: usize| moments_of(&centroids[3 * v..3 * v + 3], &anchor);
    let ring: Vec<Moments> = parallel::install(|| {
        (0..m)
            .into_par_iter()
            .with_min_len(CHUNK)
            .map(|v| {
                let mut total = [0.0; 10];
                for &u in adjacency.of(v) {
                    add_moments(&mut total, &own(u as usize));
                }
                total
            })
            .collect()
    });
    parallel::install(|| {
        (0..m)
            .into_par_iter()
            .with_min_len(CHUNK)
            .map(|v| {
                let mut t = own(v);
                for &u in adjacency.of(v) {
                    add_moments(&mut t, &own(u as usize));
                    add_moments(&mut t, &ring[u as usize]);
                }
                let n = t[0];
                let mean = Vector3::new(t[1], t[2], t[3]) / n;
                let outer = Matrix3::new(
                    t[4], t[5], t[6], //
                    t[5], t[7], t[8], //
                    t[6], t[8], t[9],
                ) / n;
                let cov = outer - mean * mean.transpose();
                smallest_eigenvector_direct(&cov)
                    .map(|e| canonical([e[0] as f32, e[1] as f32, e[2] as f32]))
            })
            .collect()
    })
}

/// 26-neighbour voxel adjacency in CSR form.
struct Adjacency {
    starts: Vec<u32>,
    neighbors: Vec<u32>,
}

impl Adjacency {
    /// `coords` are sorted lexicographically (as [`crate::voxelize`] returns them), so each
    /// `(x, y)` column is a contiguous run sorted by z, the columns are sorted by `(x, y)`, and
    /// the 3 columns `(x + dx, y − 1..=y + 1)` of a neighbour row `dx` are consecutive. A sweep
    /// over the columns keeps, per `dx`, a cursor into the column list that only moves forward,
    /// and per neighbour column a cursor into its voxels that only moves up in z: a merge, with
    /// no hashing or searching per voxel. Neighbours come out sorted by row.
    fn new(coords: &[[i32; 3]]) -> Self {
        let mut columns: Vec<(i32, i32)> = Vec::new();
        let mut column_starts: Vec<u32> = Vec::new();
        for (row, c) in coords.iter().enumerate() {
            if columns.last() != Some(&(c[0], c[1])) {
                columns.push((c[0], c[1]));
                column_starts.push(row as u32);
            }
        }
        column_starts.push(coords.len() as u32);
        let chunk_starts: Vec<usize> = (0..columns.len()).step_by(COLUMNS_PER_CHUNK).collect();
        let chunks: Vec<(Vec<u32>, Vec<u32>)> = parallel::install(|| {
            chunk_starts
                .par_iter()
                .map(|&first_column| {
                    let last_column = (first_column + COLUMNS_PER_CHUNK).min(columns.len());
                    let lo = column_starts[first_column] as usize;
                    let hi = column_starts[last_column] as usize;
                    let mut list = Vec::with_capacity(12 * (hi - lo));
                    let mut counts = Vec::with_capacity(hi - lo);
                    // Per dx: index of the first column >= (x + dx, y − 1).
                    let (x0, y0) = columns[first_column];
                    let mut cursor = [-1, 0, 1].map(|dx| {
                        columns.partition_point(|&col| col < (x0 + dx, y0.saturating_sub(1)))
                    });
                    // Up to 9 neighbour columns: (first row, end row) of their not yet passed
                    // voxels.
                    let mut near: Vec<(usize, usize)> = Vec::with_capacity(9);
                    for ci in first_column..last_column {
                        let (x, y) = columns[ci];
                        near.clear();
                        for (k, dx) in [-1, 0, 1].into_iter().enumerate() {
                            let lower = (x + dx, y.saturating_sub(1));
                            while cursor[k] < columns.len() && columns[cursor[k]] < lower {
                                cursor[k] += 1;
                            }
                            let mut j = cursor[k];
                            while j < columns.len()
                                && columns[j].0 == x + dx
                                && columns[j].1 <= y.saturating_add(1)
                            {
                                let run = column_starts[j] as usize..column_starts[j + 1] as usize;
                                near.push((run.start, run.end));
                                j += 1;
                            }
                        }
                        let rows = column_starts[ci] as usize..column_starts[ci + 1] as usize;
                        for row in rows {
                            let z = coords[row][2];
                            let before = list.len();
                            for (first, end) in &mut near {
                                while *first < *end && coords[*first][2] < z.saturating_sub(1) {
                                    *first += 1;
                                }
                                let mut q = *first;
                                while q < *end && coords[q][2] <= z.saturating_add(1) {
                                    if q != row {
                                        list.push(q as u32);
                                    }
                                    q += 1;
                                }
                            }
                            counts.push((list.len() - before) as u32);
                        }
                    }
                    (list, counts)
                })
                .collect()
        });
        Self::from_chunks(coords.len(), chunks)
    }

    /// Concatenates per-chunk neighbour lists and counts into CSR form.
    fn from_chunks(m: usize, chunks: Vec<(Vec<u32>, Vec<u32>)>) -> Self {
        let mut starts = Vec::with_capacity(m + 1);
        starts.push(0u32);
        let mut neighbors = Vec::with_capacity(chunks.iter().map(|c| c.0.len()).sum());
        for (list, counts) in chunks {
            neighbors.extend_from_slice(&list);
            for count in counts {
                let last = starts[starts.len() - 1];
                starts.push(last + count);
            }
        }
        Self { starts, neighbors }
    }

    /// Links between voxel centroids closer than `radius` (symmetric), sorted per voxel.
    fn within(centroids: &[f32], radius: f64) -> Result<Self> {
        let grid = Grid::new("points", centroids, GRID_CELLS_PER_RADIUS * radius)?;
        let m = centroids.len() / 3;
        let chunks: Vec<(Vec<u32>, Vec<u32>)> = parallel::install(|| {
            (0..m)
                .collect::<Vec<usize>>()
                .par_chunks(CHUNK)
                .map(|rows| {
                    let mut list = Vec::with_capacity(16 * rows.len());
                    let mut counts = Vec::with_capacity(rows.len());
                    for &v in rows {
                        let p = &centroids[3 * v..3 * v + 3];
                        let before = list.len();
                        grid.for_each_in_box(p, radius, |u, q| {
                            if u as usize != v && dist2(p, q) < radius * radius {
                                list.push(u);
                            }
                        });
                        list[before..].sort_unstable();
                        counts.push((list.len() - before) as u32);
                    }
                    (list, counts)
                })
                .collect()
        });
        Ok(Self::from_chunks(m, chunks))
    }

    #[inline]
    fn of(&self, v: usize) -> &[u32] {
        &self.neighbors[self.starts[v] as usize..self.starts[v + 1] as usize]
    }
}

/// Whether voxel coordinates `a` precede `b` in Morton (Z-) order with `x` the most
/// significant axis of each level, PCL's octree child index `x << 2 | y << 1 | z` (coordinates
/// relative to the grid's minimum, so non-negative).
fn morton_less(a: [u32; 3], b: [u32; 3]) -> bool {
    // The axis whose coordinates differ in the highest bit decides (ties: the earlier axis).
    let mut axis = 0;
    let mut top = 0u32;
    for k in 0..3 {
        let diff = a[k] ^ b[k];
        if top < diff && top < (top ^ diff) {
            axis = k;
            top = diff;
        }
    }
    a[axis] < b[axis]
}

/// The voxel PCL's seed octree is built around: the first one in the order PCL's voxel octree
/// lists its leaves (depth first, i.e. Morton order of the voxel coordinates).
fn first_voxel(coords: &[[i32; 3]]) -> usize {
    let mut lowest = [i32::MAX; 3];
    for c in coords {
        for a in 0..3 {
            lowest[a] = lowest[a].min(c[a]);
        }
    }
    let relative = |c: &[i32; 3]| [0, 1, 2].map(|a| c[a].abs_diff(lowest[a]));
    let mut first = 0;
    for (v, c) in coords.iter().enumerate().skip(1) {
        if morton_less(relative(c), relative(&coords[first])) {
            first = v;
        }
    }
    first
}

/// Seed voxels (step 3), sorted by voxel row.
fn select_seeds(voxels: &VoxelData, params: &VccsParams) -> Result<Vec<u32>> {
    let spacing = f64::from(params.seed_spacing);
    let grid = Grid::new("points", &voxels.centroids, spacing)?;
    let at = |row: u32| &voxels.centroids[3 * row as usize..3 * row as usize + 3];
    if voxels.coords.is_empty() {
        return Ok(Vec::new());
    }
    // PCL's seed octree puts its first point (the first voxel centroid) on a cell corner: its
    // bounding box starts one cell below it and only ever grows by whole cells.
    let first = at(first_voxel(&voxels.coords) as u32);
    let anchor = [0, 1, 2].map(|a| f64::from(first[a]));
    let cell_of =
        |p: &[f32]| [0, 1, 2].map(|a| ((f64::from(p[a]) - anchor[a]) / spacing).floor() as i64);
    let mut cells: Vec<[i64; 3]> = voxels.centroids.chunks_exact(3).map(cell_of).collect();
    cells.sort_unstable();
    cells.dedup();
    // Per occupied seed cell, the voxel nearest the cell's centre (PCL's nearest-neighbour
    // snap; it may lie in a neighbouring cell, and two cells may pick the same voxel, which
    // seeds once).
    let mut candidates: Vec<u32> = parallel::install(|| {
        cells
            .par_iter()
            .filter_map(|c| {
                let centre = [0, 1, 2].map(|a| (anchor[a] + (c[a] as f64 + 0.5) * spacing) as f32);
                grid.nearest(&centre)
            })
            .collect()
    });
    candidates.sort_unstable();
    candidates.dedup();
    // PCL: keep a seed when more than 1/20 of a planar slice through the search sphere is occupied.
    let radius = 0.5 * spacing;
    let voxel = f64::from(params.voxel_size);
    let min_voxels = 0.05 * std::f64::consts::PI * radius * radius / (voxel * voxel);
    let kept: Vec<u32> = parallel::install(|| {
        candidates
            .par_iter()
            .copied()
            .filter(|&s| {
                let mut count = 0usize;
                grid.for_each_near(at(s), 1, |_, q| {
                    if dist2(q, at(s)) < radius * radius {
                        count += 1;
                    }
                });
                count as f64 > min_voxels
            })
            .collect()
    });
    Ok(if kept.is_empty() { candidates } else { kept })
}

/// The state of the flow-constrained expansion (step 4).
struct Expansion<'a> {
    features: &'a [Feature],
    labels: Vec<u32>,
    /// Each supervoxel's seed normal: member normals are sign-aligned to it before averaging.
    reference: Vec<Vector3<f32>>,
    sums: Vec<Sums>,
    centers: Vec<Feature>,
    frontier: Vec<u32>,
    params: VccsParams,
    max_iterations: usize,
}

impl<'a> Expansion<'a> {
    fn new(features: &'a [Feature], seeds: &[u32], params: &VccsParams) -> Self {
        let mut labels = vec![NONE; features.len()];
        let reference: Vec<Vector3<f32>> =
            seeds.iter().map(|&s| features[s as usize].normal).collect();
        let mut state = Self {
            features,
            labels: Vec::new(),
            reference,
            sums: vec![Sums::default(); seeds.len()],
            centers: seeds.iter().map(|&s| features[s as usize]).collect(),
            frontier: Vec::new(),
            params: *params,
            // PCL's expansion depth (`1.8 · seed_resolution / voxel_resolution`, loop from 1).
            max_iterations: ((1.8 * params.seed_spacing / params.voxel_size).floor() as usize)
                .saturating_sub(1)
                .max(1),
        };
        for (l, &s) in seeds.iter().enumerate() {
            labels[s as usize] = l as u32;
            state.add(s as usize, l);
        }
        state.labels = labels;
        state.frontier = seeds.to_vec();
        state.frontier.sort_unstable();
        state
    }

    fn aligned_normal(&self, v: usize, l: usize) -> Vector3<f64> {
        let n = self.features[v].normal.map(f64::from);
        if n.dot(&self.reference[l].map(f64::from)) < 0.0 {
            -n
        } else {
            n
        }
    }

    fn add(&mut self, v: usize, l: usize) {
        let normal = self.aligned_normal(v, l);
        let f = self.features[v];
        let s = &mut self.sums[l];
        s.xyz += f.xyz.map(f64::from);
        s.rgb += f.rgb.map(f64::from);
        s.normal += normal;
        s.count += 1;
    }

    fn remove(&mut self, v: usize, l: usize) {
        let normal = self.aligned_normal(v, l);
        let f = self.features[v];
        let s = &mut self.sums[l];
        s.xyz -= f.xyz.map(f64::from);
        s.rgb -= f.rgb.map(f64::from);
        s.normal -= normal;
        s.count -= 1;
    }

    fn update_center(&mut self, l: usize) {
        let s = self.sums[l];
        if s.count == 0 {
            return;
        }
        let c = f64::from(s.count);
        self.centers[l] = Feature {
            xyz: (s.xyz / c).map(|x| x as f32),
            rgb: (s.rgb / c).map(|x| x as f32),
            normal: s
                .normal
                .try_normalize(1e-12)
                .map_or(self.reference[l], |n| n.map(|x| x as f32)),
        };
    }

    /// The distance of voxel `v` to supervoxel `l`'s centroid, `None` beyond `search_radius`.
    #[inline]
    fn distance(&self, v: usize, l: usize) -> Option<f32> {
        let spatial = (self.features[v].xyz - self.centers[l].xyz).norm();
        (spatial <= self.params.search_radius).then(|| self.feature_distance(v, l))
    }

    /// PCL's distance `D` of voxel `v` to supervoxel `l`'s centroid.
    #[inline]
    fn feature_distance(&self, v: usize, l: usize) -> f32 {
        let f = &self.features[v];
        let c = &self.centers[l];
        let p = &self.params;
        p.w_normal * (1.0 - f.normal.dot(&c.normal).abs())
            + p.w_color * (f.rgb - c.rgb).norm()
            + p.w_spatial * (f.xyz - c.xyz).norm() / p.seed_spacing
    }

    /// The label voxel `v` should take from the current labels, if it differs from its own.
    fn decide(&self, v: usize, adjacency: &Adjacency) -> Option<u32> {
        let own = self.labels[v];
        let mut best = own;
        let mut best_d = if own == NONE {
            f32::INFINITY
        } else {
            self.distance(v, own as usize).unwrap_or(f32::INFINITY)
        };
        let mut seen = [NONE; 64];
        let mut num_seen = 0;
        for &u in adjacency.of(v) {
            let l = self.labels[u as usize];
            if l == NONE || l == own || seen[..num_seen].contains(&l) || num_seen == seen.len() {
                continue;
            }
            seen[num_seen] = l;
            num_seen += 1;
            if let Some(d) = self.distance(v, l as usize) {
                if d.total_cmp(&best_d).then(l.cmp(&best)).is_lt() {
                    (best, best_d) = (l, d);
                }
            }
        }
        (best != own).then_some(best)
    }

    /// Runs the expansion; returns the number of iterations that changed something.
    fn run(&mut self, adjacency: &Adjacency) -> usize {
        let m = self.features.len();
        let mut marked = vec![false; m];
        let mut iterations = 0;
        for _ in 0..self.max_iterations {
            let mut candidates = Vec::new();
            for &f in &self.frontier {
                for &u in adjacency.of(f as usize) {
                    if !marked[u as usize] {
                        marked[u as usize] = true;
                        candidates.push(u);
                    }
                }
            }
            for &c in &candidates {
                marked[c as usize] = false;
            }
            candidates.sort_unstable();
            let this = &*self;
            let changes: Vec<(u32, u32)> = parallel::install(|| {
                candidates
                    .par_iter()
                    .with_min_len(CHUNK / 16)
                    .filter_map(|&v| this.decide(v as usize, adjacency).map(|l| (v, l)))
                    .collect()
            });
            if changes.is_empty() {
                break;
            }
            iterations += 1;
            let mut touched = Vec::with_capacity(2 * changes.len());
            for &(v, l) in &changes {
                let old = self.labels[v as usize];
                if old != NONE {
                    self.remove(v as usize, old as usize);
                    touched.push(old);
                }
                self.add(v as usize, l as usize);
                self.labels[v as usize] = l;
                touched.push(l);
            }
            touched.sort_unstable();
            touched.dedup();
            for l in touched {
                self.update_center(l as usize);
            }
            self.frontier = changes.into_iter().map(|(v, _)| v).collect();
        }
        iterations
    }
}

/// Step 5: labels every voxel the expansion left unlabelled; returns how many there were.
///
/// First in rings over the radius graph of the voxel centroids (`link_radius`, a few voxels, so
/// that the gaps of a sparse scan are bridged): in each ring, every unlabelled voxel with
/// labelled voxels within `link_radius` joins the one of their supervoxels with the smallest
/// distance `D` to its centroid (all decide at once, deterministic). Voxels that no chain of
/// such links reaches join the supervoxel of the nearest labelled voxel.
fn attach_unreached(
    state: &mut Expansion<'_>,
    centroids: &[f32],
    link_grid: &mut LazyGrid,
    link_radius: f32,
) -> Result<usize> {
    let mut orphans: Vec<u32> = (0..state.labels.len() as u32)
        .filter(|&v| state.labels[v as usize] == NONE)
        .collect();
    let unreached = orphans.len();
    if unreached == 0 {
        return Ok(0);
    }
    let grid = link_grid.get(centroids)?;
    let at = |v: u32| &centroids[3 * v as usize..3 * v as usize + 3];
    let radius = f64::from(link_radius);
    while !orphans.is_empty() {
        let this = &*state;
        let found: Vec<u32> = parallel::install(|| {
            orphans
                .par_iter()
                .map(|&v| {
                    let p = at(v);
                    let mut best = (f32::INFINITY, NONE);
                    grid.for_each_in_box(p, radius, |u, q| {
                        let l = this.labels[u as usize];
                        if l != NONE && dist2(p, q) < radius * radius {
                            let d = this.feature_distance(v as usize, l as usize);
                            if d.total_cmp(&best.0).then(l.cmp(&best.1)).is_lt() {
                                best = (d, l);
                            }
                        }
                    });
                    best.1
                })
                .collect()
        });
        if found.iter().all(|&l| l == NONE) {
            break;
        }
        let mut left = Vec::new();
        for (&v, l) in orphans.iter().zip(found) {
            if l == NONE {
                left.push(v);
            } else {
                state.labels[v as usize] = l;
            }
        }
        orphans = left;
    }
    if orphans.is_empty() {
        return Ok(unreached);
    }
    // Fragments out of reach: the nearest labelled voxel, found on a coarse grid (few cells to
    // search even when the fragment is far away).
    let labelled: Vec<u32> = (0..state.labels.len() as u32)
        .filter(|&v| state.labels[v as usize] != NONE)
        .collect();
    let points: Vec<f32> = labelled.iter().flat_map(|&v| at(v).to_vec()).collect();
    let coarse = Grid::new("points", &points, 8.0 * radius)?;
    let found: Vec<u32> = parallel::install(|| {
        orphans
            .par_iter()
            .map(|&v| {
                coarse
                    .nearest(at(v))
                    .map_or(NONE, |row| state.labels[labelled[row as usize] as usize])
            })
            .collect()
    });
    for (&v, l) in orphans.iter().zip(found) {
        state.labels[v as usize] = l;
    }
    Ok(unreached)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::normals::plane_normal;

    struct Rng(u64);

    impl Rng {
        fn below(&mut self, n: u64) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0 % n
        }
    }

    /// Sorted unique voxel coordinates: a few random slabs and scattered voxels, negative too.
    fn random_coords(seed: u64, count: usize) -> Vec<[i32; 3]> {
        let mut rng = Rng(seed);
        let mut coords: Vec<[i32; 3]> = (0..count)
            .map(|_| {
                let mut c = [0, 1, 2].map(|_| rng.below(24) as i32 - 12);
                // Most voxels on three planes, so that neighbourhoods look like surfaces.
                match rng.below(4) {
                    0 => c[2] = -3,
                    1 => c[0] = 5,
                    2 => c[1] = 2 + c[0] / 4,
                    _ => {}
                }
                c
            })
            .collect();
        coords.sort_unstable();
        coords.dedup();
        coords
    }

    fn brute_adjacency(coords: &[[i32; 3]]) -> Vec<Vec<u32>> {
        coords
            .iter()
            .enumerate()
            .map(|(v, c)| {
                (0..coords.len())
                    .filter(|&u| u != v && (0..3).all(|a| (coords[u][a] - c[a]).abs() <= 1))
                    .map(|u| u as u32)
                    .collect()
            })
            .collect()
    }

    #[test]
    fn adjacency_matches_brute_force() {
        for seed in 1..6 {
            let coords = random_coords(seed, 3000);
            let adjacency = Adjacency::new(&coords);
            let brute = brute_adjacency(&coords);
            for (v, expected) in brute.iter().enumerate() {
                assert_eq!(adjacency.of(v), &expected[..], "seed {seed}, voxel {v}");
            }
        }
        assert!(Adjacency::new(&[]).neighbors.is_empty());
    }

    #[test]
    fn ring_normals_match_the_brute_force_multiset() {
        let coords = random_coords(7, 4000);
        let mut rng = Rng(99);
        // Centroids: voxel centres at 2 cm, jittered within the voxel, far from the origin.
        let centroids: Vec<f32> = coords
            .iter()
            .flat_map(|c| {
                c.map(|x| {
                    (f64::from(x) + 0.5) * 0.02 + 100.0 + (rng.below(1000) as f64 - 500.0) * 4e-6
                })
                .map(|x| x as f32)
            })
            .collect();
        let adjacency = Adjacency::new(&coords);
        let ring = ring_normals(&centroids, &adjacency);
        let at = |v: u32| {
            let i = 3 * v as usize;
            [centroids[i], centroids[i + 1], centroids[i + 2]]
        };
        let mut defined = 0;
        for (v, normal) in ring.iter().enumerate() {
            // PCL's multiset: the voxel, each neighbour, and each neighbour's neighbours.
            let mut members = vec![v as u32];
            for &u in adjacency.of(v) {
                members.push(u);
                members.extend_from_slice(adjacency.of(u as usize));
            }
            let reference = plane_normal(members.iter().map(|&u| at(u)));
            match (normal, reference) {
                (Some(n), Some(r)) => {
                    let dot: f32 = (0..3).map(|a| n[a] * r[a]).sum();
                    assert!(dot > 1.0 - 1e-4, "voxel {v}: {n:?} vs {r:?}");
                    defined += 1;
                }
                // Undefined: too few voxels, or (nearly) collinear ones.
                (None, _) => {}
                (Some(n), None) => panic!("voxel {v}: {n:?}, but the reference has no plane"),
            }
        }
        assert!(defined > ring.len() * 9 / 10, "{defined} of {}", ring.len());
        // An isolated voxel and a pair have no plane.
        let lonely = Adjacency::new(&[[0, 0, 0], [0, 0, 1], [5, 5, 5]]);
        let ring = ring_normals(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.02, 0.1, 0.1, 0.1], &lonely);
        assert_eq!(ring, vec![None, None, None]);
    }

    #[test]
    fn ring_normals_of_a_tilted_plane() {
        // Voxels of the plane x + 2y + 2z = 0 (normal (1, 2, 2)/3), centroids on the plane.
        let normal = Vector3::new(1.0f64, 2.0, 2.0) / 3.0;
        let mut coords = Vec::new();
        let mut centroids = Vec::new();
        for x in -20..20 {
            for y in -20..20 {
                let z = (-(f64::from(x) + 2.0 * f64::from(y)) / 2.0).floor() as i32;
                coords.push([x, y, z]);
            }
        }
        coords.sort_unstable();
        for c in &coords {
            let (x, y) = (f64::from(c[0]) + 0.5, f64::from(c[1]) + 0.5);
            let z = -(x + 2.0 * y) / 2.0;
            centroids.extend([x, y, z].map(|v| (v * 0.02) as f32));
        }
        let ring = ring_normals(&centroids, &Adjacency::new(&coords));
        for n in &ring {
            let n = n.unwrap();
            let dot: f64 = (0..3).map(|a| f64::from(n[a]) * normal[a]).sum();
            assert!(dot > 0.9999, "{n:?}");
        }
    }

    /// Morton code with `x` the most significant axis of each level (PCL's child index).
    fn interleave(c: [u32; 3]) -> u128 {
        let mut code = 0u128;
        for bit in 0..32 {
            for (a, shift) in [(0, 2), (1, 1), (2, 0)] {
                code |= u128::from((c[a] >> bit) & 1) << (3 * bit + shift);
            }
        }
        code
    }

    #[test]
    fn morton_order_matches_interleaved_codes() {
        let mut rng = Rng(5);
        for _ in 0..20_000 {
            let scale = [4, 64, 1 << 20][rng.below(3) as usize];
            let a = [0, 1, 2].map(|_| rng.below(scale) as u32);
            let b = [0, 1, 2].map(|_| rng.below(scale) as u32);
            assert_eq!(
                morton_less(a, b),
                interleave(a) < interleave(b),
                "{a:?} {b:?}"
            );
        }
    }

    /// PCL's `selectInitialSupervoxelSeeds` by brute force: the seed lattice has a corner at
    /// the centroid of the first voxel in Morton order; per occupied cell the centroid nearest
    /// the cell's centre (ties: the lower row); kept with more than `0.05 π r² / voxel²`
    /// centroids within `r = seed_spacing / 2`.
    fn brute_seeds(voxels: &VoxelData, params: &VccsParams) -> Vec<u32> {
        let m = voxels.coords.len();
        let lowest = [0, 1, 2].map(|a| voxels.coords.iter().map(|c| c[a]).min().unwrap());
        let code =
            |v: usize| interleave([0, 1, 2].map(|a| (voxels.coords[v][a] - lowest[a]) as u32));
        let first = (0..m).min_by_key(|&v| code(v)).unwrap();
        let at = |v: usize| {
            let c = &voxels.centroids[3 * v..3 * v + 3];
            [c[0], c[1], c[2]]
        };
        let anchor = at(first).map(f64::from);
        let spacing = f64::from(params.seed_spacing);
        let mut cells: Vec<[i64; 3]> = (0..m)
            .map(|v| {
                [0, 1, 2].map(|a| ((f64::from(at(v)[a]) - anchor[a]) / spacing).floor() as i64)
            })
            .collect();
        cells.sort_unstable();
        cells.dedup();
        let mut seeds: Vec<u32> = cells
            .iter()
            .map(|c| {
                let centre = [0, 1, 2].map(|a| (anchor[a] + (c[a] as f64 + 0.5) * spacing) as f32);
                (0..m)
                    .min_by(|&a, &b| {
                        dist2(&at(a), &centre)
                            .total_cmp(&dist2(&at(b), &centre))
                            .then(a.cmp(&b))
                    })
                    .unwrap() as u32
            })
            .collect();
        seeds.sort_unstable();
        seeds.dedup();
        let radius = 0.5 * spacing;
        let voxel = f64::from(params.voxel_size);
        let min_voxels = 0.05 * std::f64::consts::PI * radius * radius / (voxel * voxel);
        let kept: Vec<u32> = seeds
            .iter()
            .copied()
            .filter(|&s| {
                let near = (0..m)
                    .filter(|&v| dist2(&at(v), &at(s as usize)) < radius * radius)
                    .count();
                near as f64 > min_voxels
            })
            .collect();
        if kept.is_empty() {
            seeds
        } else {
            kept
        }
    }

    /// A small scanned-room-like cloud: floor, two walls, a box, and sparse clutter, shifted
    /// off the origin so that neither the origin nor the minimum corner is a lattice corner.
    fn room_points(seed: u64, n: usize) -> Vec<f32> {
        let mut rng = Rng(seed);
        let mut u = |scale: f32| rng.below(1 << 20) as f32 / (1 << 20) as f32 * scale;
        let mut points = Vec::with_capacity(3 * n);
        for i in 0..n {
            let p = match i % 6 {
                0 | 1 => [u(3.1), u(2.3), u(0.01)],
                2 => [u(0.01), u(2.3), u(1.7)],
                3 => [u(3.1), u(0.01) + 2.3, u(1.7)],
                4 => [1.0 + u(0.6), 0.7 + u(0.5), 0.45 + u(0.01)],
                _ => [u(3.1), u(2.3), u(1.7)],
            };
            points.extend([p[0] - 7.3, p[1] + 12.1, p[2] + 0.37]);
        }
        points
    }

    #[test]
    fn seeds_follow_pcl() {
        for (seed, voxel_size, seed_spacing) in [(1, 0.05, 0.3), (2, 0.04, 0.5), (3, 0.1, 0.35)] {
            let points = room_points(seed, 30_000);
            let colors = vec![0.5; points.len()];
            let params = VccsParams {
                voxel_size,
                seed_spacing,
                ..VccsParams::default()
            };
            let voxels = VoxelData::new(&points, &colors, None, &params).unwrap();
            let seeds = select_seeds(&voxels, &params).unwrap();
            assert_eq!(seeds, brute_seeds(&voxels, &params), "seed {seed}");
            assert!(seeds.len() > 10, "{}", seeds.len());
        }
    }

    #[test]
    fn seed_lattice_has_a_corner_at_the_first_voxel() {
        // A 2 × 2 m floor, one point per 2 cm voxel at 1 mm from the voxel's low corner, except
        // in the first voxel (the corner one), whose point sits 1 mm from its high corner. The
        // 0.5 m lattice through that centroid (19 mm in) leaves the first row and column of
        // voxels in cells of their own: 4 × 4 interior cells plus 4 + 4 strip cells, the
        // strip cells dense enough to seed (half the search disc), so 24 seeds where a lattice
        // at the cloud's minimum would give 16 (a wall on a lattice plane seeds on both sides,
        // as in PCL).
        let mut points = Vec::new();
        for i in 0..100 {
            for j in 0..100 {
                points.extend([0.001 + 0.02 * i as f32, 0.001 + 0.02 * j as f32, 0.01]);
            }
        }
        points[0] = 0.019;
        points[1] = 0.019;
        let colors = vec![0.5; points.len()];
        let params = VccsParams::default();
        let voxels = VoxelData::new(&points, &colors, None, &params).unwrap();
        assert_eq!(voxels.coords[0], [0, 0, 0]);
        assert_eq!(first_voxel(&voxels.coords), 0);
        let seeds = select_seeds(&voxels, &params).unwrap();
        assert_eq!(seeds.len(), 24);
        assert_eq!(seeds, brute_seeds(&voxels, &params));
    }
}
