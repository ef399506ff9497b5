//! Integration tests of voxel hashing and kernel maps against brute-force oracles.

use std::collections::{BTreeMap, HashMap};

use ggsd_geom::{downsample, kernel_map, kernel_offsets, transposed_kernel_map, voxelize};
use proptest::prelude::*;

/// Oracle: floor, then a sorted map of unique rows.
fn oracle_voxelize(points: &[f64], size: f64) -> (Vec<[i64; 4]>, Vec<i64>) {
    let cells: Vec<[i64; 4]> = points
        .chunks(3)
        .map(|p| {
            [
                0,
                (p[0] / size).floor() as i64,
                (p[1] / size).floor() as i64,
                (p[2] / size).floor() as i64,
            ]
        })
        .collect();
    let mut unique: BTreeMap<[i64; 4], i64> = BTreeMap::new();
    for c in &cells {
        unique.insert(*c, 0);
    }
    for (i, v) in unique.values_mut().enumerate() {
        *v = i as i64;
    }
    let inverse = cells.iter().map(|c| unique[c]).collect();
    (unique.into_keys().collect(), inverse)
}

/// Oracle: for every output row and offset, look the neighbour up in a hash map.
fn oracle_map(inputs: &[i32], outputs: &[i32], offsets: &[i32]) -> Vec<(usize, i64, i64)> {
    let lookup: HashMap<&[i32], i64> = inputs
        .chunks(4)
        .enumerate()
        .map(|(i, r)| (r, i as i64))
        .collect();
    let mut pairs = Vec::new();
    for (k, off) in offsets.chunks(3).enumerate() {
        for (o, r) in outputs.chunks(4).enumerate() {
            let q = [r[0], r[1] + off[0], r[2] + off[1], r[3] + off[2]];
            if let Some(&i) = lookup.get(&q[..]) {
                pairs.push((k, i, o as i64));
            }
        }
    }
    pairs.sort_unstable();
    pairs
}

fn pairs_of(map: &ggsd_geom::KernelMap) -> Vec<(usize, i64, i64)> {
    let mut pairs = Vec::new();
    for k in 0..map.starts.len() - 1 {
        for p in map.starts[k] as usize..map.starts[k + 1] as usize {
            pairs.push((k, map.in_rows[p], map.out_rows[p]));
        }
    }
    pairs.sort_unstable();
    pairs
}

fn sites(raw: &[(i32, i32, i32, i32)], stride: i32) -> Vec<i32> {
    let mut rows: Vec<[i32; 4]> = raw
        .iter()
        .map(|&(b, x, y, z)| [b, x * stride, y * stride, z * stride])
        .collect();
    rows.sort_unstable();
    rows.dedup();
    rows.concat()
}

proptest! {
    #[test]
    fn voxelize_matches_oracle(
        points in prop::collection::vec(-20.0f64..20.0, 0..600).prop_map(|mut v| { v.truncate(v.len() / 3 * 3); v }),
        size in prop::sample::select(vec![0.01, 0.05, 0.5, 2.0]),
    ) {
        let got = voxelize(&points, size, None).unwrap();
        let (unique, inverse) = oracle_voxelize(&points, size);
        let coords: Vec<[i64; 4]> = got.batch_coords.chunks(4)
            .map(|r| [r[0].into(), r[1].into(), r[2].into(), r[3].into()]).collect();
        prop_assert_eq!(coords, unique);
        prop_assert_eq!(got.inverse, inverse);
    }

    #[test]
    fn kernel_maps_match_oracle(
        raw in prop::collection::vec((0..2i32, -5..5i32, -5..5i32, -5..5i32), 0..150),
        kernel_size in 2u32..4,
        dilation in 1i32..3,
        tensor_stride in prop::sample::select(vec![1, 2, 4]),
    ) {
        let coords = sites(&raw, tensor_stride);
        let offsets = kernel_offsets(kernel_size, tensor_stride * dilation).unwrap();
        let sub = kernel_map(&coords, &coords, kernel_size, tensor_stride, dilation).unwrap();
        prop_assert_eq!(pairs_of(&sub), oracle_map(&coords, &coords, &offsets));

        let coarse = downsample(&coords, tensor_stride, 2).unwrap();
        let strided_offsets = kernel_offsets(kernel_size, tensor_stride).unwrap();
        let down = kernel_map(&coords, &coarse, kernel_size, tensor_stride, 1).unwrap();
        prop_assert_eq!(pairs_of(&down), oracle_map(&coords, &coarse, &strided_offsets));

        let up = transposed_kernel_map(&coarse, &coords, kernel_size, tensor_stride, 1).unwrap();
        let swapped: Vec<_> = {
            let mut v: Vec<_> = pairs_of(&down).into_iter().map(|(k, i, o)| (k, o, i)).collect();
            v.sort_unstable();
            v
        };
        prop_assert_eq!(pairs_of(&up), swapped);
    }
}

#[test]
fn out_of_range_queries_never_wrap() {
    // A site at the edge of the packable range: its +x neighbour is unpackable and must simply be
    // absent, never aliased onto another voxel.
    let max = ggsd_geom::voxel::COORD_MAX as i32;
    let min = ggsd_geom::voxel::COORD_MIN as i32;
    let coords = [0, max, 0, 0, 0, min, 0, 0];
    let map = kernel_map(&coords, &coords, 3, 1, 1).unwrap();
    assert_eq!(map.in_rows, vec![0, 1]);
}

#[test]
fn duplicate_rows_are_refused_naming_the_first_repeat() {
    // Rows 0..4 distinct, row 4 repeats row 1: no map is right for such coordinates.
    let mut coords = sites(&[(0, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 2, 2, 2)], 1);
    coords.extend_from_within(4..8);
    let distinct = &coords[..16];
    for (result, name) in [
        (kernel_map(&coords, &coords, 3, 1, 1), "in_coords"),
        (kernel_map(&coords, distinct, 3, 1, 1), "in_coords"),
        (kernel_map(distinct, &coords, 3, 1, 1), "out_coords"),
        (
            transposed_kernel_map(distinct, &coords, 2, 1, 1),
            "out_coords",
        ),
        (
            transposed_kernel_map(&coords, distinct, 2, 1, 1),
            "in_coords",
        ),
    ] {
        let message = result.unwrap_err().to_string();
        let repeat = format!("row 4 {:?} repeats row 1", &coords[4..8]);
        assert!(
            message.starts_with(name) && message.contains(&repeat),
            "{message}"
        );
    }
    assert!(kernel_map(distinct, distinct, 3, 1, 1).is_ok());
}
