//! Integration tests of normals, VCCS, RANSAC and Euclidean clustering against brute-force
//! oracles and planted ground truth.

use ggsd_geom::{
    estimate_normals, euclidean_clusters, outdoor_superpoints, ransac_plane, supervoxels,
    VccsParams,
};
use proptest::prelude::*;

/// A small deterministic generator (splitmix64) so the tests need no extra crates.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        ggsd_geom::hash::mix64(self.0)
    }
    fn uniform(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// Oracle: O(N²) union-find, then the canonical partition (label of the first point of each).
fn brute_clusters(points: &[f32], radius: f32) -> Vec<i64> {
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            x = parent[x];
        }
        x
    }
    let n = points.len() / 3;
    let mut parent: Vec<usize> = (0..n).collect();
    for i in 0..n {
        for j in i + 1..n {
            let d2: f64 = (0..3)
                .map(|a| f64::from(points[3 * i + a] - points[3 * j + a]).powi(2))
                .sum();
            if d2 < f64::from(radius) * f64::from(radius) {
                let (a, b) = (find(&mut parent, i), find(&mut parent, j));
                parent[a.max(b)] = a.min(b);
            }
        }
    }
    canonical(
        &(0..n)
            .map(|i| find(&mut parent, i) as i64)
            .collect::<Vec<_>>(),
    )
}

/// Relabels ids in order of first appearance (compares partitions up to permutation).
fn canonical(ids: &[i64]) -> Vec<i64> {
    let mut map = std::collections::HashMap::new();
    ids.iter()
        .map(|&id| {
            let next = map.len() as i64;
            *map.entry(id).or_insert(next)
        })
        .collect()
}

proptest! {
    #[test]
    fn clusters_match_brute_force(seed in 0u64..1000, n in 1usize..400, radius in 0.02f32..0.3) {
        let mut rng = Rng(seed);
        let points: Vec<f32> = (0..3 * n).map(|_| rng.uniform() * 2.0 - 1.0).collect();
        let ids = euclidean_clusters(&points, radius, 1).unwrap();
        prop_assert_eq!(canonical(&ids), brute_clusters(&points, radius));
        prop_assert_eq!(canonical(&ids), ids);
    }
}

#[test]
fn ransac_finds_planted_plane() {
    let mut rng = Rng(7);
    // 3000 points on the tilted plane z = 0.3 x − 0.2 y + 1 with ±2 cm noise, 1000 outliers.
    let mut points = Vec::new();
    for _ in 0..3000 {
        let (x, y) = (rng.uniform() * 10.0 - 5.0, rng.uniform() * 10.0 - 5.0);
        let noise = (rng.uniform() - 0.5) * 0.04;
        points.extend_from_slice(&[x, y, 0.3 * x - 0.2 * y + 1.0 + noise]);
    }
    for _ in 0..1000 {
        points.extend_from_slice(&[
            rng.uniform() * 10.0 - 5.0,
            rng.uniform() * 10.0 - 5.0,
            rng.uniform() * 6.0 + 3.0,
        ]);
    }
    let fit = ransac_plane(&points, 0.05, 500, 0.999_999_99, 0).unwrap();
    let truth = [-0.3f32, 0.2, 1.0];
    let norm = truth.iter().map(|v| v * v).sum::<f32>().sqrt();
    let dot: f32 = (0..3).map(|a| fit.plane[a] * truth[a] / norm).sum();
    assert!(dot > 0.9999, "normal {:?}", fit.plane);
    let planted = fit.inliers[..3000].iter().filter(|&&b| b).count();
    assert_eq!(planted, 3000);
    assert!(fit.num_inliers >= 3000 && fit.num_inliers < 3050);
    // Deterministic for a seed.
    assert_eq!(
        ransac_plane(&points, 0.05, 500, 0.999_999_99, 0).unwrap(),
        fit
    );
}

#[test]
fn normals_of_a_sphere_are_radial() {
    let mut rng = Rng(3);
    let points: Vec<f32> = (0..5000)
        .flat_map(|_| {
            let v = [
                rng.uniform() - 0.5,
                rng.uniform() - 0.5,
                rng.uniform() - 0.5,
            ];
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.map(|x| x / n)
        })
        .collect();
    let normals = estimate_normals(&points, 0.15, 30).unwrap();
    for (p, n) in points.chunks(3).zip(normals.chunks(3)) {
        let dot: f32 = (0..3).map(|a| p[a] * n[a]).sum();
        assert!(dot.abs() > 0.99, "{p:?} {n:?}");
        let len: f32 = n.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((len - 1.0).abs() < 1e-5);
    }
}

/// Two touching slabs of different colour: a floor and a box on it.
fn two_objects() -> (Vec<f32>, Vec<f32>, Vec<i64>) {
    let mut rng = Rng(11);
    let (mut points, mut colors, mut labels) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..20_000 {
        let (x, y) = (rng.uniform() * 2.0, rng.uniform() * 2.0);
        let on_box = x > 0.6 && x < 1.4 && y > 0.6 && y < 1.4;
        let z = if on_box { 0.4 } else { 0.0 };
        points.extend_from_slice(&[x, y, z]);
        colors.extend_from_slice(if on_box {
            &[0.9, 0.1, 0.1]
        } else {
            &[0.5, 0.5, 0.5]
        });
        labels.push(i64::from(on_box));
    }
    (points, colors, labels)
}

#[test]
fn vccs_labels_every_point_and_respects_boundaries() {
    let (points, colors, labels) = two_objects();
    let params = VccsParams {
        voxel_size: 0.05,
        seed_spacing: 0.4,
        ..VccsParams::default()
    };
    let sv = supervoxels(&points, &colors, None, &params).unwrap();
    assert_eq!(sv.superpoint_ids.len(), labels.len());
    let k = sv.num_superpoints;
    assert!(k > 4, "{k}");
    assert!(sv
        .superpoint_ids
        .iter()
        .all(|&i| (0..k as i64).contains(&i)));
    // Contiguous ids in order of first appearance.
    assert_eq!(canonical(&sv.superpoint_ids), sv.superpoint_ids);
    // No superpoint mixes the two objects (they do not even touch at 5 cm voxels).
    let mut seen = vec![[0usize; 2]; k];
    for (&id, &l) in sv.superpoint_ids.iter().zip(&labels) {
        seen[id as usize][l as usize] += 1;
    }
    assert!(seen.iter().all(|s| s[0] == 0 || s[1] == 0), "{seen:?}");
    // Deterministic.
    assert_eq!(supervoxels(&points, &colors, None, &params).unwrap(), sv);
    // Larger seed spacing: fewer supervoxels.
    let coarse = VccsParams {
        seed_spacing: 0.8,
        ..params
    };
    assert!(
        supervoxels(&points, &colors, None, &coarse)
            .unwrap()
            .num_superpoints
            < k
    );
}

#[test]
fn vccs_labels_isolated_points() {
    // Points 1 m apart: every voxel is isolated.
    let points: Vec<f32> = (0..50).flat_map(|i| [i as f32, 0.0, 0.0]).collect();
    let colors = vec![0.5; points.len()];
    let sv = supervoxels(&points, &colors, None, &VccsParams::default()).unwrap();
    assert_eq!(sv.superpoint_ids.len(), 50);
    assert!(sv.superpoint_ids.iter().all(|&i| i >= 0));
    assert_eq!(canonical(&sv.superpoint_ids), sv.superpoint_ids);
    // No seed passes the density filter, so all candidates are kept (documented fallback).
    assert_eq!(sv.num_seeds, 50);
}

#[test]
fn vccs_rejects_bad_input() {
    let p = VccsParams::default();
    let ok = [0.0f32; 6];
    assert!(supervoxels(&[], &[], None, &p).is_err());
    assert!(supervoxels(&ok, &[0.0; 3], None, &p).is_err());
    assert!(supervoxels(&ok, &[0.0, 0.0, 0.0, 0.0, 0.0, 2.0], None, &p).is_err());
    assert!(supervoxels(&[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0], &ok, None, &p).is_err());
    assert!(supervoxels(&ok, &ok, Some(&[0.0; 3]), &p).is_err());
    for bad in [
        VccsParams {
            voxel_size: 0.0,
            ..p
        },
        VccsParams {
            seed_spacing: -1.0,
            ..p
        },
        VccsParams { w_color: -0.1, ..p },
        VccsParams {
            w_normal: f32::NAN,
            ..p
        },
    ] {
        assert!(supervoxels(&ok, &ok, None, &bad).is_err());
    }
}

#[test]
fn outdoor_road_is_one_superpoint() {
    let mut rng = Rng(5);
    let mut points = Vec::new();
    for _ in 0..4000 {
        points.extend_from_slice(&[rng.uniform() * 20.0, rng.uniform() * 20.0, 0.0]);
    }
    // Two separate "cars" above the road.
    for c in [[3.0f32, 3.0], [12.0, 15.0]] {
        for _ in 0..500 {
            points.extend_from_slice(&[
                c[0] + rng.uniform(),
                c[1] + rng.uniform(),
                0.5 + rng.uniform(),
            ]);
        }
    }
    let out = outdoor_superpoints(&points, 0.2, 0.3, 200, 0.999_999_99, 0).unwrap();
    assert!(out.superpoint_ids[..4000].iter().all(|&i| i == 0));
    let rest: Vec<f32> = points
        .chunks(3)
        .zip(&out.plane.inliers)
        .filter(|(_, &b)| !b)
        .flat_map(|(p, _)| p.to_vec())
        .collect();
    let clusters = euclidean_clusters(&rest, 0.3, 1).unwrap();
    let rest_ids: Vec<i64> = out
        .superpoint_ids
        .iter()
        .zip(&out.plane.inliers)
        .filter(|(_, &b)| !b)
        .map(|(&i, _)| i - 1)
        .collect();
    assert_eq!(rest_ids, clusters);
    assert_eq!(out.num_superpoints, 1 + 2);
}
