//! VCCS supervoxels (Papon et al., CVPR 2013) as PCL's `SupervoxelClustering` runs them, with
//! every point labelled.
//!
//! Entry point: [`vccs`]. The steps, and where ggsd departs from PCL 1.13 (on purpose):
//! 1. **Voxels.** The cloud is voxelized at `voxel_size` ([`crate::voxelize`]); a voxel carries
//!    the mean position and colour of its points and a normal: the sign-aligned mean of the given
//!    point normals, or (none given) the PCA normal of the voxel centroids within `normal_radius`
//!    ([`crate::estimate_normals`]; PCL uses the voxel's 2-ring, about 3 voxels).
//! 2. **Adjacency.** 26-neighbourhood of the voxel grid (PCL), or, with `adjacency_radius`, the
//!    voxels whose centroids are closer than that radius (bridges the gaps of sparse scans). PCL
//!    deletes voxels without neighbours; ggsd keeps them (step 5).
//! 3. **Seeds.** The voxel centroids are binned on a `seed_spacing` grid; per occupied cell the
//!    voxel nearest the mean of the cell's centroids is a seed candidate, kept when more than
//!    `0.05 · π (seed_spacing/2)² / voxel_size²` voxels lie within `seed_spacing / 2` of it (PCL's
//!    rule: 1/20 of a planar slice through the search sphere). If no candidate passes (a tiny
//!    cloud), all candidates are kept.
//! 4. **Flow-constrained expansion.** `⌊1.8 · seed_spacing / voxel_size⌋ − 1` iterations at most
//!    (PCL's depth; 17 at 5 cm voxels, 44 at 2 cm), stopping early when nothing changes. In each,
//!    every voxel adjacent to a voxel that changed label in the previous iteration may join the
//!    supervoxel of an adjacent voxel whose centroid is closer than its own, by
//!    `D = w_n·(1 − |n·n_c|) + w_c·‖rgb − rgb_c‖ + w_s·‖xyz − xyz_c‖ / seed_spacing`
//!    (PCL's distance; colours in `[0, 1]`, so `‖Δrgb‖` is PCL's `‖Δrgb‖/255`), and only within
//!    `search_radius` of that centroid (the supplement's search sphere). Unlike PCL, which lets
//!    supervoxels claim voxels one after another, all voxels decide at once from the previous
//!    labels (a Jacobi step), so the result is deterministic and the decisions run in parallel.
//!    Centroids are recomputed after every iteration.
//! 5. **Every voxel labelled.** At the paper's 2 cm most voxels of a real scan have no occupied
//!    26-neighbour, so the expansion cannot reach them. Voxels left unlabelled are attached in
//!    rings over the radius graph of the voxel centroids (`normal_radius`, default 3 voxels,
//!    bridging the gaps of sparse scans): each ring, every unlabelled voxel with labelled voxels
//!    within that radius joins the one of their supervoxels with the smallest `D` (all at once,
//!    deterministic). Voxels no chain of such links reaches (far fragments) join the supervoxel
//!    of the nearest labelled voxel. [`Supervoxels::num_attached`] counts them all.
//!
//! Ids are numbered `0..K-1` in the order of their first point.

use parry3d::na::Vector3;
use rayon::prelude::*;

use crate::error::{check_finite, check_positive, rows_of, GeomError, Result};
use crate::grid::Grid;
use crate::hash::KeyMap;
use crate::normals::{dist2, normals_with_grid, GRID_CELLS_PER_RADIUS};
use crate::parallel::{self, CHUNK};
use crate::voxel::pack;

/// No supervoxel.
const NONE: u32 = u32::MAX;
/// Neighbours kept for the voxel normals (Open3D's default `max_nn`).
const NORMAL_NEIGHBORS: usize = 30;

/// Parameters of [`vccs`]; [`Default`] gives the paper's (supplement: 2 cm voxels, 50 cm seeds,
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
    /// Radius (metres) of the voxel-normal estimation when no normals are given; `None` means
    /// `3 · voxel_size`.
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

/// The result of [`vccs`].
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
pub fn vccs(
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

    let voxels = VoxelData::new(points, colors, normals, params)?;
    let m = voxels.features.len();
    let adjacency = match params.adjacency_radius {
        None => Adjacency::new(&voxels.coords),
        Some(radius) => Adjacency::within(&voxels.centroids, radius.into())?,
    };
    let seeds = select_seeds(&voxels, params)?;
    let mut state = Expansion::new(&voxels.features, &seeds, params);
    let iterations = state.run(&adjacency);
    let link_radius = params.normal_radius.unwrap_or(3.0 * params.voxel_size);
    let num_attached = attach_unreached(&mut state, &voxels.centroids, link_radius)?;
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
        let wide: Vec<f64> = points.iter().map(|&v| f64::from(v)).collect();
        let v = crate::voxelize(&wide, params.voxel_size.into(), None)?;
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
        let mut features: Vec<Feature> = sums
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
        if normals.is_none() {
            let radius = params.normal_radius.unwrap_or(3.0 * params.voxel_size);
            let cell = GRID_CELLS_PER_RADIUS * f64::from(radius);
            let grid = Grid::new("points", &centroids, cell)?;
            let estimated = normals_with_grid(&centroids, &grid, radius, NORMAL_NEIGHBORS);
            for (f, n) in features.iter_mut().zip(estimated.chunks_exact(3)) {
                f.normal = Vector3::new(n[0], n[1], n[2]);
            }
        }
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
}

/// 26-neighbour voxel adjacency in CSR form.
struct Adjacency {
    starts: Vec<u32>,
    neighbors: Vec<u32>,
}

impl Adjacency {
    /// `coords` are sorted lexicographically (as [`crate::voxelize`] returns them), so each
    /// `(x, y)` column is a contiguous run sorted by z: 9 column lookups and short binary
    /// searches replace 26 hash probes per voxel.
    fn new(coords: &[[i32; 3]]) -> Self {
        let column = |x: i32, y: i32| pack(0, x.into(), y.into(), 0);
        let mut column_keys = Vec::new();
        let mut column_starts = Vec::new();
        for (row, c) in coords.iter().enumerate() {
            let key = column(c[0], c[1]).unwrap_or(u64::MAX);
            if column_keys.last() != Some(&key) {
                column_keys.push(key);
                column_starts.push(row as u32);
            }
        }
        column_starts.push(coords.len() as u32);
        let columns = KeyMap::from_keys(&column_keys);
        // Chunks of rows, each one flat list plus per-row counts: no allocation per voxel.
        let chunks: Vec<(Vec<u32>, Vec<u32>)> = parallel::install(|| {
            coords
                .par_chunks(CHUNK)
                .enumerate()
                .map(|(chunk, rows)| {
                    let mut list = Vec::with_capacity(12 * rows.len());
                    let mut counts = Vec::with_capacity(rows.len());
                    for (k, c) in rows.iter().enumerate() {
                        let row = chunk * CHUNK + k;
                        let before = list.len();
                        for dx in -1..=1 {
                            for dy in -1..=1 {
                                let Some(col) =
                                    column(c[0] + dx, c[1] + dy).and_then(|k| columns.get(k))
                                else {
                                    continue;
                                };
                                let lo = column_starts[col as usize] as usize;
                                let hi = column_starts[col as usize + 1] as usize;
                                let run = &coords[lo..hi];
                                let first = run.partition_point(|q| q[2] < c[2] - 1);
                                for (j, q) in run[first..].iter().enumerate() {
                                    if q[2] > c[2] + 1 {
                                        break;
                                    }
                                    if lo + first + j != row {
                                        list.push((lo + first + j) as u32);
                                    }
                                }
                            }
                        }
                        counts.push((list.len() - before) as u32);
                    }
                    (list, counts)
                })
                .collect()
        });
        let mut starts = Vec::with_capacity(coords.len() + 1);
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
        Ok(Self { starts, neighbors })
    }

    #[inline]
    fn of(&self, v: usize) -> &[u32] {
        &self.neighbors[self.starts[v] as usize..self.starts[v + 1] as usize]
    }
}

/// Seed voxels (step 3), in seed-cell order.
fn select_seeds(voxels: &VoxelData, params: &VccsParams) -> Result<Vec<u32>> {
    let spacing = f64::from(params.seed_spacing);
    let grid = Grid::new("points", &voxels.centroids, spacing)?;
    let at = |row: u32| &voxels.centroids[3 * row as usize..3 * row as usize + 3];
    let candidates: Vec<u32> = grid
        .occupied()
        .filter_map(|rows| {
            let mut mean = [0f64; 3];
            for &r in rows {
                for (a, m) in mean.iter_mut().enumerate() {
                    *m += f64::from(at(r)[a]);
                }
            }
            let mean = mean.map(|m| (m / rows.len() as f64) as f32);
            rows.iter()
                .copied()
                .min_by(|&a, &b| dist2(at(a), &mean).total_cmp(&dist2(at(b), &mean)))
        })
        .collect();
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
    link_radius: f32,
) -> Result<usize> {
    let mut orphans: Vec<u32> = (0..state.labels.len() as u32)
        .filter(|&v| state.labels[v as usize] == NONE)
        .collect();
    let unreached = orphans.len();
    if unreached == 0 {
        return Ok(0);
    }
    let at = |v: u32| &centroids[3 * v as usize..3 * v as usize + 3];
    let radius = f64::from(link_radius);
    let grid = Grid::new("points", centroids, GRID_CELLS_PER_RADIUS * radius)?;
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
