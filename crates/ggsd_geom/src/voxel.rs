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

/// Voxelizes `points` (`(N, 3)` row-major, metres) at `voxel_size` metres: voxel `floor(p / s)`.
///
/// `batch` (`(N,)`, values `0..=BATCH_MAX`) hashes several scenes at once without collisions; without
/// it every point is in batch 0. Empty input gives empty output.
///
/// Computed in `f64` so that the bins are exactly NumPy's `floor(points / voxel_size)` even for
/// large (georeferenced) coordinates; `f32` input converts to `f64` exactly.
///
/// ```
/// let v = ggsd_geom::voxelize(&[0.01, 0.0, 0.0, -0.01, 0.0, 0.0, 0.015, 0.0, 0.0], 0.02, None).unwrap();
/// assert_eq!(v.batch_coords, vec![0, -1, 0, 0, 0, 0, 0, 0]);
/// assert_eq!(v.inverse, vec![1, 0, 1]);
/// assert_eq!(v.counts, vec![1, 2]);
/// ```
pub fn voxelize(points: &[f64], voxel_size: f64, batch: Option<&[i64]>) -> Result<Voxelization> {
    check_positive("voxel_size", voxel_size)?;
    let n = rows_of("points", points.len(), 3)?;
    check_finite("points", points)?;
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
    // Reserved fallibly (the size comes from the caller); filled in place by `par_extend`.
    let mut keys: Vec<u64> = memory::try_with_capacity("points", "the (N,) voxel keys", n)?;
    parallel::install(|| {
        keys.par_extend(
            points
                .par_chunks(3)
                .enumerate()
                .with_min_len(CHUNK)
                .map(|(i, p)| {
                    let cell = |v: f64| {
                        let c = (v / voxel_size).floor();
                        if c >= COORD_MIN as f64 && c <= COORD_MAX as f64 {
                            Some(c as i64)
                        } else {
                            None
                        }
                    };
                    let b = batch.map_or(0, |b| b[i]);
                    match (cell(p[0]), cell(p[1]), cell(p[2])) {
                        (Some(x), Some(y), Some(z)) => pack(b, x, y, z).unwrap_or(INVALID_KEY),
                        _ => INVALID_KEY,
                    }
                }),
        );
    });
    if let Some(i) = keys.iter().position(|&k| k == INVALID_KEY) {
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
