//! Voxel hashing: packing of batched integer coordinates, voxelization of point clouds and the
//! strided (downsampled) coordinates of a sparse convolution.
//!
//! Coordinates are `[batch, x, y, z]` rows of `i32` (batch first, as MinkowskiEngine and spconv).
//! A row packs losslessly into a `u64` key whose integer order is the lexicographic order of the
//! rows, so sorting keys sorts voxels exactly like `np.unique(coords, axis=0)` does.

use rayon::prelude::*;

use crate::error::{check_finite, check_positive, rows_of, GeomError, Result};
use crate::hash::KeyMap;
use crate::memory;
use crate::parallel::{self, CHUNK};
use crate::sort::{RadixPlan, Slots, RADIX_CHUNK};

/// How many positions ahead [`CompactKeys::walk`] prefetches inverse-map slots (16–64 all
/// gave the same on a 2-core VM; 8 less).
const PREFETCH_DISTANCE: usize = 16;
/// Bits per spatial coordinate in a packed key.
const COORD_BITS: u32 = 18;
/// Bits for the batch index in a packed key.
const BATCH_BITS: u32 = 64 - 3 * COORD_BITS;
/// Smallest packable spatial coordinate (voxel units).
pub const COORD_MIN: i64 = -(1 << (COORD_BITS - 1));
/// Largest packable spatial coordinate. One below the 18-bit maximum so that no valid key equals
/// [`INVALID_KEY`].
pub const COORD_MAX: i64 = (1 << (COORD_BITS - 1)) - 2;
/// Largest batch index.
pub const BATCH_MAX: i64 = (1 << BATCH_BITS) - 1;
/// A key no valid coordinate packs to.
pub const INVALID_KEY: u64 = u64::MAX;

const COORD_MASK: u64 = (1 << COORD_BITS) - 1;

/// Packs `[batch, x, y, z]` into an order-preserving key, or `None` when a value is out of the
/// packable range (`0..=BATCH_MAX` for the batch, `COORD_MIN..=COORD_MAX` for x, y, z).
#[inline]
#[must_use]
pub fn pack(batch: i64, x: i64, y: i64, z: i64) -> Option<u64> {
    if !(0..=BATCH_MAX).contains(&batch) {
        return None;
    }
    let mut key = batch as u64;
    for c in [x, y, z] {
        if !(COORD_MIN..=COORD_MAX).contains(&c) {
            return None;
        }
        key = (key << COORD_BITS) | ((c - COORD_MIN) as u64);
    }
    Some(key)
}

/// Inverse of [`pack`].
#[inline]
#[must_use]
pub fn unpack(key: u64) -> [i32; 4] {
    let coord = |shift: u32| (((key >> shift) & COORD_MASK) as i64 + COORD_MIN) as i32;
    [
        (key >> (3 * COORD_BITS)) as i32,
        coord(2 * COORD_BITS),
        coord(COORD_BITS),
        coord(0),
    ]
}

/// Packs rows of `[batch, x, y, z]`; the error names the first row that does not fit.
pub(crate) fn pack_rows(name: &'static str, coords: &[i32]) -> Result<Vec<u64>> {
    let keys: Vec<u64> = parallel::install(|| {
        coords
            .par_chunks(4)
            .map(|r| {
                pack(r[0].into(), r[1].into(), r[2].into(), r[3].into()).unwrap_or(INVALID_KEY)
            })
            .collect()
    });
    if let Some(row) = keys.iter().position(|&k| k == INVALID_KEY) {
        let r = &coords[4 * row..4 * row + 4];
        return Err(GeomError::value(
            name,
            format!(
                "row {row} = {r:?} is outside the packable range (batch 0..={BATCH_MAX}, \
                 x/y/z {COORD_MIN}..={COORD_MAX})"
            ),
        ));
    }
    Ok(keys)
}

/// Sorted unique keys and, for every input key, the row of its key in that list.
fn unique_with_inverse(keys: &[u64]) -> (Vec<u64>, Vec<i64>) {
    parallel::install(|| {
        let mut unique = keys.to_vec();
        unique.par_sort_unstable();
        unique.dedup();
        let map = KeyMap::from_keys(&unique);
        let inverse = keys
            .par_iter()
            .with_min_len(CHUNK)
            .map(|&k| map.get(k).map_or(-1, i64::from))
            .collect();
        (unique, inverse)
    })
}

fn unpack_all(keys: &[u64]) -> Vec<i32> {
    parallel::install(|| keys.par_iter().flat_map_iter(|&k| unpack(k)).collect())
}

/// The occupied voxels of a (batch of) point cloud(s).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Voxelization {
    /// `(M, 4)` row-major `[batch, x, y, z]` in voxel units, sorted lexicographically.
    pub batch_coords: Vec<i32>,
    /// `(N,)` the row of each input point's voxel in `batch_coords`.
    pub inverse: Vec<i64>,
    /// `(M,)` points per voxel.
    pub counts: Vec<i64>,
}

/// Point coordinates [`voxelize`] takes: `f32` or `f64`, binned in `f64` (`f32` widens exactly).
pub trait Coordinate: Copy + Send + Sync + Into<f64> + std::fmt::Debug {}
impl Coordinate for f32 {}
impl Coordinate for f64 {}

/// Voxelizes `points` (`(N, 3)` row-major, metres) at `voxel_size` metres: voxel `floor(p / s)`.
///
/// `batch` (`(N,)`, values `0..=BATCH_MAX`) hashes several scenes at once without collisions; without
/// it every point is in batch 0. Empty input gives empty output.
///
/// Each coordinate is binned in `f64`, so the bins are exactly NumPy's `floor(points / voxel_size)`
/// in float64 even for large (georeferenced) coordinates; `f32` points widen exactly, one value
/// at a time (no float64 copy of the cloud).
///
/// ```
/// let v = ggsd_geom::voxelize(&[0.01, 0.0, 0.0, -0.01, 0.0, 0.0, 0.015, 0.0, 0.0], 0.02, None).unwrap();
/// assert_eq!(v.batch_coords, vec![0, -1, 0, 0, 0, 0, 0, 0]);
/// assert_eq!(v.inverse, vec![1, 0, 1]);
/// assert_eq!(v.counts, vec![1, 2]);
/// ```
pub fn voxelize<T: Coordinate>(
    points: &[T],
    voxel_size: f64,
    batch: Option<&[i64]>,
) -> Result<Voxelization> {
    check_positive("voxel_size", voxel_size)?;
    let n = rows_of("points", points.len(), 3)?;
    if let Some(b) = batch {
        if b.len() != n {
            return Err(GeomError::shape(
                "batch",
                format!("({n},)"),
                format!("({},)", b.len()),
            ));
        }
        if let Some(i) = b.iter().position(|v| !(0..=BATCH_MAX).contains(v)) {
            return Err(GeomError::value(
                "batch",
                format!(
                    "values must be in 0..={BATCH_MAX}, got {} at index {i}",
                    b[i]
                ),
            ));
        }
    }
    if let Some(compact) = CompactKeys::of(points, voxel_size, batch) {
        return compact.voxelization(points, voxel_size, batch);
    }
    // Huge extents with many points (or invalid input, which `point_keys` reports): the packed
    // keys, sorted by comparison.
    let keys = point_keys(points, voxel_size, batch)?;
    let (unique, inverse) = unique_with_inverse(&keys);
    let mut counts = vec![0i64; unique.len()];
    for &row in &inverse {
        counts[row as usize] += 1;
    }
    Ok(Voxelization {
        batch_coords: unpack_all(&unique),
        inverse,
        counts,
    })
}

/// The packed key of every point's voxel. A non-finite coordinate or a voxel outside the packable
/// range packs to [`INVALID_KEY`] and is reported after the pass (non-finite values first).
fn point_keys<T: Coordinate>(
    points: &[T],
    voxel_size: f64,
    batch: Option<&[i64]>,
) -> Result<Vec<u64>> {
    let n = points.len() / 3;
    let inverse_size = 1.0 / voxel_size;
    // Reserved fallibly (the size comes from the caller); filled in place by `par_extend`.
    let mut keys: Vec<u64> = memory::try_with_capacity("points", "the (N,) voxel keys", n)?;
    parallel::install(|| {
        keys.par_extend(
            points
                .par_chunks(3)
                .enumerate()
                .with_min_len(CHUNK)
                .map(|(i, p)| {
                    // A non-finite value gives `None` too.
                    let cell = |v: T| voxel_index(v.into(), voxel_size, inverse_size);
                    let b = batch.map_or(0, |b| b[i]);
                    match (cell(p[0]), cell(p[1]), cell(p[2])) {
                        (Some(x), Some(y), Some(z)) => pack(b, x, y, z).unwrap_or(INVALID_KEY),
                        _ => INVALID_KEY,
                    }
                }),
        );
    });
    if let Some(i) = keys.iter().position(|&k| k == INVALID_KEY) {
        check_finite("points", points)?;
        let p = &points[3 * i..3 * i + 3];
        return Err(GeomError::value(
            "points",
            format!(
                "point {i} = {p:?} lies outside the packable voxel range {COORD_MIN}..={COORD_MAX} \
                 at voxel_size {voxel_size} (about ±{:.0} m); use a larger voxel_size or recentre the cloud",
                COORD_MAX as f64 * voxel_size
            ),
        ));
    }
    Ok(keys)
}

/// The voxel index `floor(v / s)` of a coordinate, with the quotient rounded as IEEE division
/// rounds it (NumPy's `np.floor(v / s)` in float64), or `None` outside `COORD_MIN..=COORD_MAX`
/// or for a non-finite `v`. `inverse` is `1 / s`.
///
/// Fast path: `q = v · inverse` is within 1.5 ulp of the exact `v / s` and the rounded quotient
/// within 0.5 ulp, so their floors can only differ when an integer lies within 2 ulp of `q`
/// (at most 2⁻³⁴ inside the packable range); the margin, 2⁻²⁴, is far wider, and within it (a
/// few points in ten million) the division decides. The floor is a truncating conversion
/// corrected by one below zero: `f64::floor` is a libm call on baseline x86-64, several times
/// the cost of the rest. NaN and infinities fail the range tests and give `None`.
#[inline]
fn voxel_index(v: f64, s: f64, inverse: f64) -> Option<i64> {
    const MARGIN: f64 = 1.0 / (1_u64 << 24) as f64;
    let q = v * inverse;
    if let Some(c) = floor_near_range(q) {
        let fraction = q - c as f64;
        if fraction > MARGIN && fraction < 1.0 - MARGIN {
            return (COORD_MIN..=COORD_MAX).contains(&c).then_some(c);
        }
    }
    // Points on voxel faces (walls of a room at whole multiples of the size) come here.
    floor_near_range(v / s).filter(|c| (COORD_MIN..=COORD_MAX).contains(c))
}

/// `floor(v / s)` with the quotient rounded as IEEE division rounds it (NumPy's
/// `np.floor(v / s)` in float64), for quotients of magnitude below 2⁵¹ (callers bound them to
/// the packable range). Branch-free, so that a loop of them vectorises (divisions too): the
/// quotient is rounded to an integer by adding and subtracting `1.5 · 2⁵²`, whose low bits are
/// then the integer, and stepped down by one where rounding went up.
#[inline]
pub(crate) fn floor_div(v: f64, s: f64) -> i64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 · 2⁵²
    let q = v / s;
    let shifted = q + MAGIC;
    let rounded = shifted - MAGIC;
    (shifted.to_bits() as i64 - MAGIC.to_bits() as i64) - i64::from(rounded > q)
}

/// `floor(q)` for `q` within a voxel of the packable range, else `None` (its floor is outside
/// the range then; NaN fails the test).
#[inline]
fn floor_near_range(q: f64) -> Option<i64> {
    if q > (COORD_MIN - 2) as f64 && q < (COORD_MAX + 2) as f64 {
        // Exact: |q| < 2⁵³, so `t as f64` is exact and `t > q` exactly when q < 0 is fractional.
        let t = q as i64;
        Some(t - i64::from(t as f64 > q))
    } else {
        None
    }
}

/// The voxel keys of one cloud packed into as few bits as its extent needs: each of the fields
/// batch, x, y, z (in that order, most significant first) minus its minimum over the cloud, in
/// just enough bits for its range, above the point's index. Subtracting a per-field constant and
/// narrowing the fields keeps the lexicographic order of `[batch, x, y, z]`, so sorting these
/// values sorts the voxels as the packed keys do; a room at 2 cm needs ~26 key bits.
struct CompactKeys {
    /// Per field (batch, x, y, z): its minimum over the cloud (voxel units), the bit width of
    /// its range and the position of its lowest bit in the compact value.
    min: [i64; 4],
    width: [u32; 4],
    shift: [u32; 4],
    /// Bits of the point index in the low end of a compact value.
    index_bits: u32,
    /// Bits of the compact key above `index_bits`.
    key_bits: u32,
}

/// Faults in every page of a calloc'd buffer (one write of zero per 4 KiB page, in address
/// order), as [`memory::zeroed_resident`] does, inside the caller's own parallel tasks.
fn fault_in(values: &mut [i64]) {
    const PAGE_VALUES: usize = 4096 / std::mem::size_of::<i64>();
    // Opaque to the optimiser, which could otherwise drop stores of zeros into memory it knows
    // came zeroed from the allocator.
    let values = std::hint::black_box(values);
    for value in values.iter_mut().step_by(PAGE_VALUES) {
        *value = 0;
    }
}

/// Per-axis extremes of the coordinates, whether they are all finite, and the batch extremes.
#[derive(Clone, Copy)]
struct Bounds {
    lo: [f64; 3],
    hi: [f64; 3],
    finite: bool,
    batch: [i64; 2],
}

impl Bounds {
    const EMPTY: Self = Self {
        lo: [f64::INFINITY; 3],
        hi: [f64::NEG_INFINITY; 3],
        finite: true,
        batch: [i64::MAX, i64::MIN],
    };

    fn merge(self, other: Self) -> Self {
        Self {
            lo: std::array::from_fn(|a| self.lo[a].min(other.lo[a])),
            hi: std::array::from_fn(|a| self.hi[a].max(other.hi[a])),
            finite: self.finite && other.finite,
            batch: [
                self.batch[0].min(other.batch[0]),
                self.batch[1].max(other.batch[1]),
            ],
        }
    }

    /// The bounds of `points` (and of `batch`), in parallel over fixed chunks.
    fn of<T: Coordinate>(points: &[T], batch: Option<&[i64]>) -> Self {
        let chunk = crate::sort::RADIX_CHUNK;
        parallel::install(|| {
            points
                .par_chunks(3 * chunk)
                .enumerate()
                .map(|(c, rows)| {
                    let mut b = Self::of_rows(rows);
                    if let Some(batch) = batch {
                        for &v in &batch[c * chunk..(c * chunk + rows.len() / 3)] {
                            b.batch = [b.batch[0].min(v), b.batch[1].max(v)];
                        }
                    } else {
                        b.batch = [0, 0];
                    }
                    b
                })
                .reduce(|| Self::EMPTY, Self::merge)
        })
    }

    /// The coordinate bounds of `(N, 3)` rows, four rows (12 values) at a time in independent
    /// lanes that the compiler vectorises (branch-free minimum, maximum and `v · 0`, which is NaN
    /// exactly for a non-finite `v`).
    #[inline]
    fn of_rows<T: Coordinate>(rows: &[T]) -> Self {
        const LANES: usize = 12;
        let mut lo = [f64::INFINITY; LANES];
        let mut hi = [f64::NEG_INFINITY; LANES];
        let mut nan = [0.0_f64; LANES];
        let blocks = rows.chunks_exact(LANES);
        let rest = blocks.remainder();
        let mut lane = |k: usize, v: f64| {
            lo[k] = if v < lo[k] { v } else { lo[k] };
            hi[k] = if v > hi[k] { v } else { hi[k] };
            nan[k] += v * 0.0;
        };
        for block in blocks {
            for (k, &v) in block.iter().enumerate() {
                lane(k, v.into());
            }
        }
        for (k, &v) in rest.iter().enumerate() {
            lane(k, v.into());
        }
        let mut b = Self::EMPTY;
        for k in 0..LANES {
            b.lo[k % 3] = b.lo[k % 3].min(lo[k]);
            b.hi[k % 3] = b.hi[k % 3].max(hi[k]);
            b.finite &= nan[k] == 0.0;
        }
        b
    }
}

/// `v << shift` for a field value `v`: a field of width 0 (an empty range) is 0, so its shift
/// of 64 at the top of the layout, which wraps, still gives 0. Branch-free.
#[inline]
fn shifted(v: u64, shift: u32) -> u64 {
    v.wrapping_shl(shift)
}

fn bit_width(v: u64) -> u32 {
    u64::BITS - v.leading_zeros()
}

impl CompactKeys {
    /// The compact layout of the cloud, or `None` when key and index do not fit in 64 bits
    /// (clouds of huge extent and many points), or when a coordinate is not finite or a voxel
    /// not packable ([`voxelize`] then takes the packed keys, and reports those errors).
    ///
    /// `floor(v / s)` is monotonic in `v`, so the voxel index range of every axis is that of its
    /// extreme coordinates: one pass over the points, no key buffer.
    fn of<T: Coordinate>(points: &[T], voxel_size: f64, batch: Option<&[i64]>) -> Option<Self> {
        let n = points.len() / 3;
        if n == 0 || n > u32::MAX as usize {
            return None;
        }
        let bounds = Bounds::of(points, batch);
        if !bounds.finite {
            return None;
        }
        let inverse = 1.0 / voxel_size;
        let mut min = [bounds.batch[0], 0, 0, 0];
        let mut max = [bounds.batch[1], 0, 0, 0];
        for a in 0..3 {
            min[a + 1] = voxel_index(bounds.lo[a], voxel_size, inverse)?;
            max[a + 1] = voxel_index(bounds.hi[a], voxel_size, inverse)?;
        }
        let width: [u32; 4] = std::array::from_fn(|f| bit_width((max[f] - min[f]) as u64));
        let index_bits = bit_width(n as u64 - 1);
        let key_bits: u32 = width.iter().sum();
        if key_bits + index_bits > 64 {
            return None;
        }
        let mut shift = [0; 4];
        let mut at = index_bits;
        for f in (0..4).rev() {
            shift[f] = at;
            at += width[f];
        }
        Some(Self {
            min,
            width,
            shift,
            index_bits,
            key_bits,
        })
    }

    /// The voxelization of `points`: compact keys (with the first radix pass's histograms
    /// counted as they are written), a parallel radix sort, and one parallel walk over the
    /// sorted keys that writes every output once.
    ///
    /// Two `(N,)` buffers of `u64`: the keys, and the sort's scratch, which ends as the inverse
    /// map (the sort leaves the sorted keys in either; the other is free). Fresh memory is first
    /// touched at a few GB/s on some machines, so no other `(N,)` buffer is made.
    fn voxelization<T: Coordinate>(
        &self,
        points: &[T],
        voxel_size: f64,
        batch: Option<&[i64]>,
    ) -> Result<Voxelization> {
        let n = points.len() / 3;
        let plan = RadixPlan::new(self.index_bits, self.key_bits);
        let buckets = plan.first_buckets();
        let mut keys: Vec<i64> = memory::zeroed("points", "the (N,) voxel keys", n)?;
        // The sort's scratch, which may end as the inverse map. Its first writes (the scatter)
        // are scattered: its pages are faulted in here, in address order, alongside the keys,
        // which costs less than faulting them in in the order of those writes.
        let mut scratch: Vec<i64> = memory::zeroed("points", "the (N,) inverse map", n)?;
        let mut first_counts: Vec<u32> = memory::try_filled(
            "points",
            "the radix counts",
            n.div_ceil(RADIX_CHUNK) * buckets,
            0,
        )?;
        parallel::install(|| {
            bytemuck::cast_slice_mut::<i64, u64>(&mut keys)
                .par_chunks_mut(RADIX_CHUNK)
                .zip(points.par_chunks(3 * RADIX_CHUNK))
                .zip(first_counts.par_chunks_mut(buckets))
                .zip(scratch.par_chunks_mut(RADIX_CHUNK))
                .enumerate()
                .for_each(|(c, (((out, rows), counts), pages))| {
                    fault_in(pages);
                    let first = c * RADIX_CHUNK;
                    self.keys_of_chunk(first, rows, batch, voxel_size, (&plan, counts), out);
                });
        });
        let in_scratch = parallel::install(|| {
            plan.sort(
                bytemuck::cast_slice_mut(&mut keys),
                bytemuck::cast_slice_mut(&mut scratch),
                Some(first_counts),
            )
        });
        let (sorted, mut inverse) = if in_scratch {
            (scratch, keys)
        } else {
            (keys, scratch)
        };
        let (batch_coords, counts) = self.walk(bytemuck::cast_slice(&sorted), &mut inverse)?;
        Ok(Voxelization {
            batch_coords,
            inverse,
            counts,
        })
    }

    /// The compact values of the points `first..` (`rows`, `(len, 3)`) into `out`, and the
    /// first radix digit's histogram into `counts`.
    ///
    /// Blocks of points: first the voxel index of every coordinate of the block ([`floor_div`],
    /// one flat loop the compiler vectorises, divisions included), then the keys.
    fn keys_of_chunk<T: Coordinate>(
        &self,
        first: usize,
        rows: &[T],
        batch: Option<&[i64]>,
        voxel_size: f64,
        (plan, counts): (&RadixPlan, &mut [u32]),
        out: &mut [u64],
    ) {
        const BLOCK: usize = 512;
        let mut cells = [0_i64; 3 * BLOCK];
        for (block, (out, rows)) in out
            .chunks_mut(BLOCK)
            .zip(rows.chunks(3 * BLOCK))
            .enumerate()
        {
            let cells = &mut cells[..rows.len()];
            crate::simd::floor_div_block(cells, rows, voxel_size);
            let first = first + block * BLOCK;
            for (j, (k, c)) in out.iter_mut().zip(cells.chunks_exact(3)).enumerate() {
                let i = first + j;
                let b = batch.map_or(0, |b| b[i]);
                let mut key = i as u64 | shifted((b - self.min[0]) as u64, self.shift[0]);
                for (a, &cell) in c.iter().enumerate() {
                    key |= shifted((cell - self.min[a + 1]) as u64, self.shift[a + 1]);
                }
                *k = key;
                counts[plan.first_digit(key)] += 1;
            }
        }
    }

    /// Walks the sorted compact keys: one row per run of equal keys (in key order, so packed-key
    /// order), its coordinates and count, and every point's row into `inverse`. Two parallel
    /// passes over fixed chunks: the rows that start in each chunk, then the writes (a row may
    /// span chunks: the chunks after its first add their share to its count afterwards).
    fn walk(&self, sorted: &[u64], inverse: &mut [i64]) -> Result<(Vec<i32>, Vec<i64>)> {
        let index_bits = self.index_bits;
        let index_mask = (1_u64 << index_bits) - 1;
        // A row starts at position p when p's key differs from the one before.
        let starts_row =
            |p: usize| p == 0 || sorted[p] >> index_bits != sorted[p - 1] >> index_bits;
        let chunks = sorted.len().div_ceil(RADIX_CHUNK);
        let rows_per_chunk: Vec<usize> = parallel::install(|| {
            (0..chunks)
                .into_par_iter()
                .map(|c| {
                    // The chunk's values and the one before: each differing pair starts a row.
                    let end = ((c + 1) * RADIX_CHUNK).min(sorted.len());
                    let pairs = &sorted[(c * RADIX_CHUNK).saturating_sub(1)..end];
                    usize::from(c == 0)
                        + pairs
                            .windows(2)
                            .filter(|w| w[0] >> index_bits != w[1] >> index_bits)
                            .count()
                })
                .collect()
        });
        let rows: usize = rows_per_chunk.iter().sum();
        // Calloc'd: the pages are first touched by the writes below, once.
        let mut batch_coords: Vec<i32> = memory::zeroed("points", "the (M, 4) voxels", 4 * rows)?;
        let mut counts: Vec<i64> = memory::zeroed("points", "the (M,) counts", rows)?;
        // Each chunk's rows, in order.
        let mut parts = Vec::with_capacity(chunks);
        let (mut coords_left, mut counts_left) = (&mut batch_coords[..], &mut counts[..]);
        let mut first_row = 0;
        for &r in &rows_per_chunk {
            let (coords_part, coords_rest) = coords_left.split_at_mut(4 * r);
            let (counts_part, counts_rest) = counts_left.split_at_mut(r);
            parts.push((first_row, coords_part, counts_part));
            (coords_left, counts_left) = (coords_rest, counts_rest);
            first_row += r;
        }
        let out = Slots::of(bytemuck::cast_slice_mut(inverse));
        // Per chunk: how many of its first positions continue the row of the chunk before.
        let heads: Vec<i64> = parallel::install(|| {
            parts
                .into_par_iter()
                .enumerate()
                .map(|(c, (first_row, coords, counts))| {
                    let start = c * RADIX_CHUNK;
                    let end = (start + RADIX_CHUNK).min(sorted.len());
                    let write = |v: u64, row: usize| {
                        // SAFETY: `inverse` has `sorted.len()` slots and stays borrowed mutably
                        // (unused otherwise) until every thread returns. The index bits of the
                        // sorted values are a permutation of `0..n` (each point's index, once),
                        // so every slot is written once, by one thread, and read by none.
                        #[allow(unsafe_code)]
                        unsafe {
                            out.write((v & index_mask) as usize, row as u64);
                        }
                    };
                    // The head: positions that continue the row of the chunk before.
                    let mut p = start;
                    while p < end && !starts_row(p) {
                        write(sorted[p], first_row - 1);
                        p += 1;
                    }
                    let head = (p - start) as i64;
                    if p == end {
                        return head;
                    }
                    // Without branches (on room scans a row has one to a few points, so whether
                    // a position starts a row is a coin flip): every position (re)writes its
                    // row's coordinates and its count so far.
                    let mut r = 0;
                    let mut row_start = p;
                    let mut previous = sorted[p] >> index_bits;
                    for (p, &v) in sorted.iter().enumerate().take(end).skip(p) {
                        // The inverse map's writes are scattered: their lines are asked for
                        // ahead (20-25 % less time for this loop on 1M points).
                        if let Some(&ahead) = sorted.get(p + PREFETCH_DISTANCE) {
                            out.prefetch((ahead & index_mask) as usize);
                        }
                        let key = v >> index_bits;
                        let new = key != previous;
                        previous = key;
                        r += usize::from(new);
                        row_start = if new { p } else { row_start };
                        coords[4 * r..4 * r + 4].copy_from_slice(&self.coords_of(v));
                        counts[r] = (p + 1 - row_start) as i64;
                        write(v, first_row + r);
                    }
                    head
                })
                .collect()
        });
        let mut first_row = 0;
        for (&head, &r) in heads.iter().zip(&rows_per_chunk) {
            if head > 0 {
                counts[first_row - 1] += head;
            }
            first_row += r;
        }
        Ok((batch_coords, counts))
    }

    /// `[batch, x, y, z]` of a compact value.
    #[inline]
    fn coords_of(&self, compact: u64) -> [i32; 4] {
        std::array::from_fn(|f| {
            // A field of width 0 is 0 (its mask is), whatever a shift of 64 wraps to.
            let v = compact.wrapping_shr(self.shift[f]) & ((1_u64 << self.width[f]) - 1);
            (v as i64 + self.min[f]) as i32
        })
    }
}

/// Checks `(M, 4)` batch coordinates whose x, y, z must be multiples of `tensor_stride`.
pub(crate) fn check_on_grid(name: &'static str, coords: &[i32], tensor_stride: i32) -> Result<()> {
    rows_of(name, coords.len(), 4)?;
    if tensor_stride <= 0 {
        return Err(GeomError::value(
            "tensor_stride",
            format!("must be >= 1, got {tensor_stride}"),
        ));
    }
    let off_grid = coords
        .chunks_exact(4)
        .position(|r| r[1..].iter().any(|c| c.rem_euclid(tensor_stride) != 0));
    match off_grid {
        None => Ok(()),
        Some(row) => Err(GeomError::value(
            name,
            format!(
                "row {row} = {:?} is not on the tensor_stride {tensor_stride} grid \
                 (x, y, z must be multiples of it)",
                &coords[4 * row..4 * row + 4]
            ),
        )),
    }
}

/// The output coordinates of a strided convolution: every input voxel `[b, x, y, z]` at tensor
/// stride `t` maps to `[b, ⌊x/(t·s)⌋·t·s, …]`; returns the unique ones, sorted, `(M', 4)`
/// row-major. This is MinkowskiEngine's stride-`s` coordinate map.
pub fn downsample(coords: &[i32], tensor_stride: i32, stride: i32) -> Result<Vec<i32>> {
    check_on_grid("coords", coords, tensor_stride)?;
    if stride <= 0 {
        return Err(GeomError::value(
            "stride",
            format!("must be >= 1, got {stride}"),
        ));
    }
    let out_stride = tensor_stride.checked_mul(stride).ok_or_else(|| {
        GeomError::value(
            "stride",
            format!("tensor_stride × stride overflows: {tensor_stride} × {stride}"),
        )
    })?;
    let coarse: Vec<i32> = parallel::install(|| {
        coords
            .par_chunks(4)
            .flat_map_iter(|r| {
                let snap = |c: i32| c.div_euclid(out_stride) * out_stride;
                [r[0], snap(r[1]), snap(r[2]), snap(r[3])]
            })
            .collect()
    });
    let mut keys = pack_rows("coords", &coarse)?;
    parallel::install(|| keys.par_sort_unstable());
    keys.dedup();
    Ok(unpack_all(&keys))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_round_trips_and_orders() {
        let rows = [
            [0, COORD_MIN, 0, 5],
            [0, -1, 7, 3],
            [0, 0, 0, 0],
            [1, COORD_MIN, COORD_MIN, COORD_MIN],
            [BATCH_MAX, COORD_MAX, COORD_MAX, COORD_MAX],
        ];
        let keys: Vec<u64> = rows
            .iter()
            .map(|r| pack(r[0], r[1], r[2], r[3]).unwrap())
            .collect();
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
        assert!(keys.iter().all(|&k| k != INVALID_KEY));
        for (r, &k) in rows.iter().zip(&keys) {
            let u = unpack(k);
            assert_eq!(u.map(i64::from), *r);
        }
        assert_eq!(pack(0, COORD_MAX + 1, 0, 0), None);
        assert_eq!(pack(-1, 0, 0, 0), None);
    }

    #[test]
    fn voxelize_rejects_bad_input() {
        assert!(voxelize(&[0.0; 3], 0.0, None).is_err());
        assert!(voxelize(&[0.0; 4], 0.1, None).is_err());
        assert!(voxelize(&[f64::NAN, 0.0, 0.0], 0.1, None).is_err());
        assert!(voxelize(&[1e9, 0.0, 0.0], 0.01, None).is_err());
        assert!(voxelize(&[0.0; 3], 0.1, Some(&[2000])).is_err());
        assert!(voxelize(&[0.0; 3], 0.1, Some(&[0, 0])).is_err());
    }

    #[test]
    fn batches_do_not_collide() {
        let v = voxelize(&[0.0; 6], 0.1, Some(&[1, 0])).unwrap();
        assert_eq!(v.batch_coords, vec![0, 0, 0, 0, 1, 0, 0, 0]);
        assert_eq!(v.inverse, vec![1, 0]);
    }

    /// The comparison-sort path (what every cloud took before the radix sort), as the oracle.
    fn by_comparison_sort(points: &[f64], size: f64, batch: Option<&[i64]>) -> Voxelization {
        let keys = point_keys(points, size, batch).unwrap();
        let (unique, inverse) = unique_with_inverse(&keys);
        let mut counts = vec![0i64; unique.len()];
        for &row in &inverse {
            counts[row as usize] += 1;
        }
        Voxelization {
            batch_coords: unpack_all(&unique),
            inverse,
            counts,
        }
    }

    fn check_against_oracle(points: &[f64], size: f64, batch: Option<&[i64]>) {
        let expected = by_comparison_sort(points, size, batch);
        assert_eq!(voxelize(points, size, batch).unwrap(), expected);
        let narrow: Vec<f32> = points.iter().map(|&v| v as f32).collect();
        let wide: Vec<f64> = narrow.iter().map(|&v| f64::from(v)).collect();
        assert_eq!(
            voxelize(&narrow, size, batch).unwrap(),
            by_comparison_sort(&wide, size, batch)
        );
    }

    #[test]
    fn radix_path_matches_comparison_sort() {
        let mut uniform = crate::test_rng::unit(7);
        // A room-sized uniform cloud (several radix chunks, two passes), with negative
        // coordinates, in one batch and in several.
        let n = 100_000;
        let points: Vec<f64> = (0..3 * n).map(|_| uniform() * 6.0 - 2.0).collect();
        let batch: Vec<i64> = (0..n).map(|i| i64::from(i % 5) * 200).collect();
        check_against_oracle(&points, 0.02, None);
        check_against_oracle(&points, 0.02, Some(&batch));
        check_against_oracle(&points, 0.5, Some(&batch));
        // One point; all points in one voxel (no key bits); duplicates in input order.
        check_against_oracle(&[-0.3, 0.1, 7.0], 0.02, None);
        let same: Vec<f64> = (0..3 * 5000).map(|i| 0.001 * f64::from(i % 7)).collect();
        check_against_oracle(&same, 0.1, None);
        // Voxels of more points than a walk chunk (rows that span chunks), and a room's faces:
        // coordinates on whole multiples of the size, in random order.
        let big: Vec<f64> = (0..3 * 150_000)
            .map(|i: usize| [0.01, 0.23, 0.51][(i / 3) % 3] + 0.001 * (i % 3) as f64)
            .collect();
        check_against_oracle(&big, 0.1, None);
        let faces: Vec<f64> = (0..3 * 60_000)
            .map(|_| {
                let v = uniform() * 4.0 - 1.0;
                if uniform() < 0.5 {
                    (v / 0.02).round() * 0.02
                } else {
                    v
                }
            })
            .collect();
        check_against_oracle(&faces, 0.02, None);
        // Extents at the packing limit: 18 bits per axis and 10 batch bits leave no index
        // bits, so the comparison sort runs; with one batch (54 key bits) the radix sort does.
        let s = 0.01;
        let lo = COORD_MIN as f64 * s + 1e-4;
        let hi = COORD_MAX as f64 * s + 1e-4;
        let corners: Vec<f64> = (0..64)
            .flat_map(|i| {
                [
                    if i & 1 == 0 { lo } else { hi },
                    if i & 2 == 0 { lo } else { hi },
                    if i & 4 == 0 { lo } else { hi },
                ]
            })
            .collect();
        let batch: Vec<i64> = (0..64)
            .map(|i| if i & 8 == 0 { 0 } else { BATCH_MAX })
            .collect();
        check_against_oracle(&corners, s, None);
        check_against_oracle(&corners, s, Some(&batch));
        assert!(CompactKeys::of(&corners, s, Some(&batch)).is_none());
        assert!(CompactKeys::of(&corners, s, None).is_some());
    }

    #[test]
    fn voxel_index_is_numpy_floor_of_the_division() {
        // Random values, values a few ulps around multiples of the size (where a product with the
        // reciprocal and the division can round to different sides), and the range's ends.
        let mut uniform = crate::test_rng::unit(11);
        for s in [0.02, 0.05, 0.1, 0.3, 1.0 / 3.0, 7.0] {
            let inverse = 1.0 / s;
            let mut values: Vec<f64> = (0..20_000).map(|_| (uniform() - 0.5) * 2e3).collect();
            for k in (-3000..3000).filter(|&k| k != 0) {
                let mut v = f64::from(k) * s;
                for _ in 0..4 {
                    v = f64::from_bits(v.to_bits() - 1);
                }
                for _ in 0..8 {
                    values.push(v);
                    v = f64::from_bits(v.to_bits() + 1);
                }
            }
            values.extend([
                COORD_MIN as f64 * s,
                (COORD_MAX + 1) as f64 * s,
                -0.0,
                1e300,
            ]);
            for v in values {
                let c = (v / s).floor();
                let expected = (c >= COORD_MIN as f64 && c <= COORD_MAX as f64).then_some(c as i64);
                assert_eq!(voxel_index(v, s, inverse), expected, "v {v:e}, s {s}");
                // The branch-free floor of the radix path, and its AVX2 block form.
                if let Some(c) = expected {
                    assert_eq!(floor_div(v, s), c, "v {v:e}, s {s}");
                    let mut block = [0];
                    crate::simd::floor_div_block(&mut block, &[v], s);
                    assert_eq!(block[0], c, "v {v:e}, s {s}");
                }
            }
        }
        assert_eq!(voxel_index(f64::NAN, 0.1, 10.0), None);
        assert_eq!(voxel_index(f64::NEG_INFINITY, 0.1, 10.0), None);
    }

    #[test]
    fn non_finite_is_reported_before_range() {
        let err = voxelize(&[1e9, 0.0, 0.0, f64::NAN, 0.0, 0.0], 0.01, None).unwrap_err();
        assert!(err.to_string().contains("finite"), "{err}");
        let err = voxelize(&[1e9_f32, 0.0, 0.0], 0.01, None).unwrap_err();
        assert!(err.to_string().contains("packable"), "{err}");
    }

    #[test]
    fn downsample_snaps_to_coarse_grid() {
        let coords = [0, -1, 0, 1, 0, -2, 1, 0, 0, 3, 3, 3];
        assert_eq!(
            downsample(&coords, 1, 2).unwrap(),
            vec![0, -2, 0, 0, 0, 2, 2, 2]
        );
        assert!(downsample(&coords, 2, 2).is_err()); // -1 is not on the stride-2 grid
    }
}
