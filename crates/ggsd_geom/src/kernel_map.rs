//! Kernel maps of sparse convolutions: for each kernel offset, the (input row, output row) pairs
//! whose coordinates differ by that offset.
//!
//! Conventions (MinkowskiEngine's):
//! * Coordinates are `(M, 4)` `[batch, x, y, z]` rows at a *tensor stride* `t`: x, y, z are
//!   multiples of `t` in units of the finest voxel.
//! * A kernel of odd size `k` is centred, offsets `{-(k-1)/2, …, (k-1)/2} · t · d`; an even kernel
//!   starts at the output site, offsets `{0, …, k-1} · t · d` (so a `k = 2`, stride-2 convolution
//!   gathers the 2×2×2 block that [`crate::downsample`] snaps to its output).
//! * Offsets are enumerated with x varying fastest: index `ix + k·iy + k²·iz`.
//! * The convolution computes `out[o] += W[kernel] ᵀ · in[i]` for every pair `(i, o)` of `kernel`:
//!   `in_coord[i] = out_coord[o] + offset[kernel]`, same batch.

use rayon::prelude::*;

use crate::error::{rows_of, GeomError, Result};
use crate::hash::KeyMap;
use crate::memory;
use crate::parallel::{self, CHUNK};
use crate::voxel::{check_on_grid, pack, pack_rows};

/// Largest supported kernel size (the MinkUNet stem uses 5).
pub const MAX_KERNEL_SIZE: u32 = 9;

/// The pairs of a sparse convolution, grouped by kernel offset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KernelMap {
    /// `(K, 3)` row-major kernel offsets in finest-voxel units.
    pub offsets: Vec<i32>,
    /// `(P,)` input rows of all pairs, grouped by offset.
    pub in_rows: Vec<i64>,
    /// `(P,)` output rows, aligned with `in_rows`.
    pub out_rows: Vec<i64>,
    /// `(K + 1,)` the pairs of offset `k` are `starts[k]..starts[k + 1]`.
    pub starts: Vec<i64>,
}

impl KernelMap {
    /// Swaps the roles of inputs and outputs: the map of the transposed convolution.
    #[must_use]
    pub fn transposed(self) -> Self {
        Self {
            offsets: self.offsets,
            in_rows: self.out_rows,
            out_rows: self.in_rows,
            starts: self.starts,
        }
    }
}

/// The offsets of a `kernel_size³` kernel whose taps are `spacing` apart, x fastest.
pub fn kernel_offsets(kernel_size: u32, spacing: i32) -> Result<Vec<i32>> {
    if kernel_size == 0 || kernel_size > MAX_KERNEL_SIZE {
        return Err(GeomError::value(
            "kernel_size",
            format!("must be in 1..={MAX_KERNEL_SIZE}, got {kernel_size}"),
        ));
    }
    let k = kernel_size as i32;
    let first = if k % 2 == 1 { -(k - 1) / 2 } else { 0 };
    let mut offsets = Vec::with_capacity(3 * (k * k * k) as usize);
    for iz in 0..k {
        for iy in 0..k {
            for ix in 0..k {
                for i in [ix, iy, iz] {
                    offsets.push((first + i) * spacing);
                }
            }
        }
    }
    Ok(offsets)
}

/// The kernel map of a convolution from `in_coords` (at `tensor_stride`) to `out_coords`, kernel
/// `kernel_size³`, dilation `dilation`. For a stride-1 ("submanifold") convolution pass the same
/// coordinates twice; for a stride-`s` convolution pass [`crate::downsample`]'s output as
/// `out_coords`. Both coordinate sets must have distinct rows (a duplicate row is an error
/// naming it: [`crate::voxelize`] and [`crate::downsample`] give distinct rows).
///
/// Output pairs are grouped by offset; their order within an offset is deterministic (independent
/// of the thread count). For a submanifold map (`in_coords == out_coords`, odd kernel) only half
/// the offsets are looked up: the pairs of `-δ` are those of `δ` swapped, and the centre offset is
/// the identity.
///
/// ```
/// let coords = [0, 0, 0, 0, 0, 1, 0, 0];
/// let map = ggsd_geom::kernel_map(&coords, &coords, 3, 1, 1).unwrap();
/// // The centre offset pairs every site with itself; (+1, 0, 0) and (-1, 0, 0) link the two.
/// assert_eq!(map.in_rows.len(), 4);
/// ```
pub fn kernel_map(
    in_coords: &[i32],
    out_coords: &[i32],
    kernel_size: u32,
    tensor_stride: i32,
    dilation: i32,
) -> Result<KernelMap> {
    check_on_grid("in_coords", in_coords, tensor_stride)?;
    rows_of("out_coords", out_coords.len(), 4)?;
    let n_in = in_coords.len() / 4;
    if n_in >= u32::MAX as usize {
        return Err(GeomError::value(
            "in_coords",
            format!("has {n_in} rows, more than u32::MAX"),
        ));
    }
    if dilation <= 0 {
        return Err(GeomError::value(
            "dilation",
            format!("must be >= 1, got {dilation}"),
        ));
    }
    let spacing = tensor_stride
        .checked_mul(dilation)
        .ok_or_else(|| GeomError::value("dilation", "tensor_stride × dilation overflows i32"))?;
    let offsets = kernel_offsets(kernel_size, spacing)?;
    let volume = offsets.len() / 3;

    let symmetric = kernel_size % 2 == 1 && in_coords == out_coords;
    let in_keys = pack_rows("in_coords", in_coords)?;
    // Duplicate input rows would make a map no convolution has (a lookup finds one of them, the
    // symmetric shortcut pairs both): refused, found while the table is built.
    let table = KeyMap::from_unique_keys(&in_keys)
        .map_err(|(first, repeat)| duplicate_row("in_coords", in_coords, first, repeat))?;
    if !symmetric {
        // Output rows must be packable too (a wrong row would silently find no neighbours), and
        // distinct, as the outputs of a convolution are.
        let out_keys = pack_rows("out_coords", out_coords)?;
        KeyMap::from_unique_keys(&out_keys)
            .map_err(|(first, repeat)| duplicate_row("out_coords", out_coords, first, repeat))?;
    }

    let centre = volume / 2;
    // Offsets looked up in the hash table: all of them, or those before the centre when the map
    // is symmetric.
    let searched = if symmetric { centre } else { volume };

    // Each chunk of output rows yields, per searched offset, its (in, out) pairs in output order;
    // chunks are concatenated in order, so the result does not depend on scheduling.
    let per_chunk: Vec<Vec<Vec<(u32, u32)>>> = parallel::install(|| {
        out_coords
            .par_chunks(4 * CHUNK)
            .enumerate()
            .map(|(chunk, rows)| {
                let mut pairs = vec![Vec::new(); searched];
                for (j, r) in rows.chunks_exact(4).enumerate() {
                    let o = (chunk * CHUNK + j) as u32;
                    let (b, x, y, z) = (
                        i64::from(r[0]),
                        i64::from(r[1]),
                        i64::from(r[2]),
                        i64::from(r[3]),
                    );
                    for (k, off) in offsets.chunks_exact(3).take(searched).enumerate() {
                        let query = pack(
                            b,
                            x + i64::from(off[0]),
                            y + i64::from(off[1]),
                            z + i64::from(off[2]),
                        );
                        if let Some(i) = query.and_then(|key| table.get(key)) {
                            pairs[k].push((i, o));
                        }
                    }
                }
                pairs
            })
            .collect()
    });

    let (starts, in_rows, out_rows) = assemble(&per_chunk, volume, symmetric, in_coords.len() / 4)?;
    Ok(KernelMap {
        offsets,
        in_rows,
        out_rows,
        starts,
    })
}

/// The error for row `repeat` of `coords` (`(M, 4)`), equal to the earlier row `first`.
fn duplicate_row(name: &'static str, coords: &[i32], first: usize, repeat: usize) -> GeomError {
    GeomError::value(
        name,
        format!(
            "must not contain duplicate rows, row {repeat} {:?} repeats row {first}",
            &coords[4 * repeat..4 * repeat + 4]
        ),
    )
}

/// Per-chunk lookup results → `(starts, in_rows, out_rows)` in (offset, chunk) order. For a
/// symmetric map, fills the centre with the identity and each mirrored offset with its twin's
/// pairs swapped.
fn assemble(
    per_chunk: &[Vec<Vec<(u32, u32)>>],
    volume: usize,
    symmetric: bool,
    n_rows: usize,
) -> Result<(Vec<i64>, Vec<i64>, Vec<i64>)> {
    let centre = volume / 2;
    let group_len = |k: usize| -> usize {
        if symmetric && k == centre {
            n_rows
        } else {
            let source = if symmetric && k > centre {
                volume - 1 - k
            } else {
                k
            };
            per_chunk.iter().map(|c| c[source].len()).sum()
        }
    };
    let mut starts = Vec::with_capacity(volume + 1);
    starts.push(0i64);
    for k in 0..volume {
        starts.push(starts[k] + group_len(k) as i64);
    }
    // Concatenate in (offset, chunk) order: a sequential copy, cheap next to the lookups.
    let n_pairs = starts[volume] as usize;
    let mut in_rows = memory::try_with_capacity("in_coords", "the kernel map's in_rows", n_pairs)?;
    let mut out_rows =
        memory::try_with_capacity("in_coords", "the kernel map's out_rows", n_pairs)?;
    for k in 0..volume {
        if symmetric && k == centre {
            in_rows.extend(0..n_rows as i64);
            out_rows.extend(0..n_rows as i64);
            continue;
        }
        let mirrored = symmetric && k > centre;
        let source = if mirrored { volume - 1 - k } else { k };
        for chunk in per_chunk {
            let (ins, outs): (Vec<i64>, Vec<i64>) = chunk[source]
                .iter()
                .map(|&(i, o)| {
                    if mirrored {
                        (i64::from(o), i64::from(i))
                    } else {
                        (i64::from(i), i64::from(o))
                    }
                })
                .unzip();
            in_rows.extend(ins);
            out_rows.extend(outs);
        }
    }
    Ok((starts, in_rows, out_rows))
}

/// The kernel map of a transposed convolution from coarse `in_coords` (at tensor stride
/// `tensor_stride × stride`) back to fine `out_coords` (at `tensor_stride`): the pairs of the
/// forward convolution fine → coarse with inputs and outputs swapped, so a stride-2 kernel-2
/// transposed convolution exactly inverts the corresponding downsampling.
pub fn transposed_kernel_map(
    in_coords: &[i32],
    out_coords: &[i32],
    kernel_size: u32,
    tensor_stride: i32,
    dilation: i32,
) -> Result<KernelMap> {
    rows_of("in_coords", in_coords.len(), 4)?;
    kernel_map(out_coords, in_coords, kernel_size, tensor_stride, dilation)
        .map(KernelMap::transposed)
        .map_err(|e| match e {
            // Report argument names as the caller passed them.
            GeomError::Value {
                name: "in_coords",
                message,
            } => GeomError::Value {
                name: "out_coords",
                message,
            },
            GeomError::Value {
                name: "out_coords",
                message,
            } => GeomError::Value {
                name: "in_coords",
                message,
            },
            GeomError::Shape {
                name: "out_coords",
                expected,
                actual,
            } => GeomError::Shape {
                name: "in_coords",
                expected,
                actual,
            },
            GeomError::Shape {
                name: "in_coords",
                expected,
                actual,
            } => GeomError::Shape {
                name: "out_coords",
                expected,
                actual,
            },
            other => other,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_follow_minkowski_engine() {
        let o = kernel_offsets(3, 2).unwrap();
        assert_eq!(o.len(), 81);
        assert_eq!(&o[..3], &[-2, -2, -2]);
        assert_eq!(&o[3..6], &[0, -2, -2]); // x fastest
        assert_eq!(&o[39..42], &[0, 0, 0]); // centre is index 13
        assert_eq!(kernel_offsets(2, 1).unwrap()[..6], [0, 0, 0, 1, 0, 0]);
        assert!(kernel_offsets(0, 1).is_err());
    }

    #[test]
    fn strided_map_covers_each_fine_voxel_once() {
        let fine = [0, 0, 0, 0, 0, 1, 1, 1, 0, 2, 0, 0, 1, 0, 0, 0];
        let coarse = crate::downsample(&fine, 1, 2).unwrap();
        let map = kernel_map(&fine, &coarse, 2, 1, 1).unwrap();
        let mut seen: Vec<i64> = map.in_rows.clone();
        seen.sort_unstable();
        assert_eq!(seen, vec![0, 1, 2, 3]);
        let up = transposed_kernel_map(&coarse, &fine, 2, 1, 1).unwrap();
        assert_eq!(up.out_rows.len(), 4);
    }
}
