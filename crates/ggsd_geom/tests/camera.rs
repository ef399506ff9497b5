//! Integration tests of projection, fusion and mesh rendering against brute-force oracles.

use ggsd_geom::{
    project_points, project_visible_points, Camera, Depth, DepthTest, FeatureMap,
    FusionAccumulator, Layout, MeshRaycaster, PointBlocks, Sampling,
};
use proptest::prelude::*;

const EYE: [f64; 16] = [
    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
];

/// A rigid pose from Euler angles and a translation.
fn pose(a: f64, b: f64, c: f64, t: [f64; 3]) -> [f64; 16] {
    let (sa, ca) = a.sin_cos();
    let (sb, cb) = b.sin_cos();
    let (sc, cc) = c.sin_cos();
    let r = [
        [cb * cc, -cb * sc, sb],
        [sa * sb * cc + ca * sc, -sa * sb * sc + ca * cc, -sa * cb],
        [-ca * sb * cc + sa * sc, ca * sb * sc + sa * cc, ca * cb],
    ];
    [
        r[0][0], r[0][1], r[0][2], t[0], r[1][0], r[1][1], r[1][2], t[1], r[2][0], r[2][1],
        r[2][2], t[2], 0.0, 0.0, 0.0, 1.0,
    ]
}

/// Oracle: the documented formulas, one point at a time.
fn oracle_pixel(
    p: &[f64],
    k: &[f64; 9],
    m: &[f64; 16],
    size: [usize; 2],
    border: i64,
    depth: Option<(&[u16], f64)>,
) -> Option<(i64, i64)> {
    let x = m[0] * p[0] + m[1] * p[1] + m[2] * p[2] + m[3];
    let y = m[4] * p[0] + m[5] * p[1] + m[6] * p[2] + m[7];
    let z = m[8] * p[0] + m[9] * p[1] + m[10] * p[2] + m[11];
    if z <= 0.0 {
        return None;
    }
    let u = ((k[0] * x + k[1] * y) / z + k[2]).round_ties_even();
    let v = ((k[4] * y) / z + k[5]).round_ties_even();
    let (h, w) = (size[0] as f64, size[1] as f64);
    let b = border as f64;
    if u < b || u >= w - b || v < b || v >= h - b {
        return None;
    }
    let (row, col) = (v as i64, u as i64);
    if let Some((image, scale)) = depth {
        let d = f64::from(image[row as usize * size[1] + col as usize]) / scale;
        if d <= 0.0 || (z - d).abs() > 0.25 * d {
            return None;
        }
    }
    Some((row, col))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    #[test]
    fn projection_matches_oracle(
        angles in prop::array::uniform3(-3.2f64..3.2),
        t in prop::array::uniform3(-1.0f64..1.0),
        coords in prop::collection::vec(-3.0f64..3.0, 300..900),
        border in 0usize..5,
        seed in 0u64..1000,
    ) {
        let n = coords.len() / 3;
        let points = &coords[..3 * n];
        let k = [40.0, 0.3, 15.5, 0.0, 41.0, 11.5, 0.0, 0.0, 1.0];
        let m = pose(angles[0], angles[1], angles[2], [t[0], t[1], t[2] + 2.0]);
        let size = [24, 32];
        let cam = Camera::new(&k, &m, size).unwrap();
        let depth: Vec<u16> = (0..size[0] * size[1])
            .map(|i| ((i as u64 * 2_654_435_761 + seed) % 4000) as u16)
            .collect();
        let test = DepthTest {
            depth: Depth::Raw { values: &depth, scale: 1000.0 },
            relative_tolerance: 0.25,
            absolute_tolerance: 0.0,
        };
        for with_depth in [false, true] {
            let got = project_points(points, &cam, with_depth.then_some(&test), border).unwrap();
            for i in 0..n {
                let expected = oracle_pixel(
                    &points[3 * i..3 * i + 3], &k, &m, size, border as i64,
                    with_depth.then_some((&depth[..], 1000.0)),
                );
                let pixel = (got.pixels[2 * i], got.pixels[2 * i + 1]);
                prop_assert_eq!(got.visible[i], expected.is_some());
                prop_assert_eq!(pixel, expected.unwrap_or((-1, -1)));
            }
            // The compact form lists exactly the visible points, with the same pixels.
            let compact =
                project_visible_points(points, &cam, with_depth.then_some(&test), border).unwrap();
            let indices: Vec<i64> = (0..n).filter(|&i| got.visible[i]).map(|i| i as i64).collect();
            let pixels: Vec<i32> = (0..n)
                .filter(|&i| got.visible[i])
                .flat_map(|i| [got.pixels[2 * i] as i32, got.pixels[2 * i + 1] as i32])
                .collect();
            prop_assert_eq!(compact.indices, indices);
            prop_assert_eq!(compact.pixels, pixels);
        }
    }

    #[test]
    fn fusion_from_camera_is_bitwise_fusion_of_projected_pixels(
        poses in prop::collection::vec(
            (prop::array::uniform3(-3.2f64..3.2), prop::array::uniform3(-1.0f64..1.0)), 1..4,
        ),
        coords in prop::collection::vec(-3.0f64..3.0, 600..1500),
        bilinear in any::<bool>(),
        with_depth in any::<bool>(),
        border in 0usize..4,
    ) {
        let n = coords.len() / 3;
        let points = &coords[..3 * n];
        let (c, size) = (21usize, [24usize, 32usize]);
        let k = [40.0, 0.3, 15.5, 0.0, 41.0, 11.5, 0.0, 0.0, 1.0];
        let sampling = if bilinear { Sampling::Bilinear } else { Sampling::Nearest };
        let depth: Vec<u16> = (0..size[0] * size[1]).map(|i| (500 + i * 7 % 3500) as u16).collect();
        let test = DepthTest {
            depth: Depth::Raw { values: &depth, scale: 1000.0 },
            relative_tolerance: 0.25,
            absolute_tolerance: 0.0,
        };
        let test = with_depth.then_some(&test);
        let data: Vec<f32> = (0..c * 12 * 16).map(|i| ((i * 37 % 101) as f32).sin()).collect();
        let map = FeatureMap { data: &data, channels: c, height: 12, width: 16, layout: Layout::ChannelsFirst };
        let mut direct = FusionAccumulator::new(n, c).unwrap();
        let mut projected = FusionAccumulator::new(n, c).unwrap();
        let mut culled = FusionAccumulator::new(n, c).unwrap();
        let blocks = PointBlocks::new(points).unwrap();
        for (angles, t) in &poses {
            let m = pose(angles[0], angles[1], angles[2], [t[0], t[1], t[2] + 2.0]);
            let cam = Camera::new(&k, &m, size).unwrap();
            direct.add_view_from_camera(points, &cam, test, border, &map, sampling).unwrap();
            culled.add_view_from_blocks(&blocks, &cam, test, border, &map, sampling).unwrap();
            let p = project_points(points, &cam, test, border).unwrap();
            projected.add_view(&p.pixels, size, &map, sampling, None).unwrap();
        }
        prop_assert_eq!(direct.counts(), projected.counts());
        prop_assert_eq!(direct.means().unwrap(), projected.means().unwrap());
        prop_assert_eq!(culled.means().unwrap(), projected.means().unwrap());
        // A non-finite feature at a sampled pixel: an error, and a closed accumulator.
        let cam = Camera::new(&k, &EYE, size).unwrap();
        let bad = vec![f32::NAN; data.len()];
        let bad = FeatureMap { data: &bad, ..map };
        if project_points(points, &cam, test, border).unwrap().visible.contains(&true) {
            prop_assert!(direct.add_view_from_camera(points, &cam, test, border, &bad, sampling).is_err());
            prop_assert!(direct.means().is_err());
        }
    }

    #[test]
    fn fusion_matches_naive_mean(
        views in prop::collection::vec(
            (prop::collection::vec(-1i64..12, 40), prop::collection::vec(-5.0f32..5.0, 37 * 6 * 8)),
            1..5,
        ),
        bilinear in any::<bool>(),
        c in prop::sample::select(vec![3usize, 16, 37]),
    ) {
        // 20 points, 12×16 image, c-channel 6×8 feature maps (scale 0.5); 3, 16 and 37 channels
        // cover a partial, a full, and full + partial groups of the gather.
        let (n, size) = (20usize, [12usize, 16usize]);
        let sampling = if bilinear { Sampling::Bilinear } else { Sampling::Nearest };
        let mut acc = FusionAccumulator::new(n, c).unwrap();
        let mut acc_last = FusionAccumulator::new(n, c).unwrap();
        let mut sums = vec![0.0f64; n * c];
        let mut counts = vec![0u32; n];
        for (raw, data) in &views {
            // Pixels: negative = unseen; rows in 0..12, cols in 0..16.
            let pixels: Vec<i64> = raw
                .chunks(2)
                .flat_map(|rc| if rc[0] < 0 { [-1, -1] } else { [rc[0], (rc[1] + 4).min(15)] })
                .collect();
            let data = &data[..c * 48];
            let map = FeatureMap { data, channels: c, height: 6, width: 8, layout: Layout::ChannelsFirst };
            acc.add_view(&pixels, size, &map, sampling, None).unwrap();
            // The same map in (h, w, C) memory order: bitwise the same sums.
            let last: Vec<f32> =
                (0..48).flat_map(|px| (0..c).map(move |ch| data[ch * 48 + px])).collect();
            let last = FeatureMap { data: &last, layout: Layout::ChannelsLast, ..map };
            acc_last.add_view(&pixels, size, &last, sampling, None).unwrap();
            for i in 0..n {
                let (r, col) = (pixels[2 * i], pixels[2 * i + 1]);
                if r < 0 {
                    continue;
                }
                counts[i] += 1;
                // Pixel centre in feature coordinates, clamped to the centres.
                let y = ((r as f64 + 0.5) * 0.5 - 0.5).clamp(0.0, 5.0);
                let x = ((col as f64 + 0.5) * 0.5 - 0.5).clamp(0.0, 7.0);
                for ch in 0..c {
                    let at = |yy: usize, xx: usize| f64::from(data[ch * 48 + yy * 8 + xx]);
                    let value = if bilinear {
                        let (y0, x0) = (y.floor(), x.floor());
                        let (ty, tx) = (y - y0, x - x0);
                        let (y0, x0) = (y0 as usize, x0 as usize);
                        let (y1, x1) = ((y0 + 1).min(5), (x0 + 1).min(7));
                        (1.0 - ty) * (1.0 - tx) * at(y0, x0) + (1.0 - ty) * tx * at(y0, x1)
                            + ty * (1.0 - tx) * at(y1, x0) + ty * tx * at(y1, x1)
                    } else {
                        at((y + 0.5).floor() as usize, (x + 0.5).floor() as usize)
                    };
                    sums[i * c + ch] += value;
                }
            }
        }
        let fused = acc.means().unwrap();
        prop_assert_eq!(acc.counts(), &counts[..]);
        prop_assert_eq!(&acc_last.means().unwrap(), &fused);
        let mut row = 0;
        for i in 0..n {
            prop_assert_eq!(fused.feature_mask[i], counts[i] > 0);
            if counts[i] > 0 {
                for ch in 0..c {
                    let expected = sums[i * c + ch] / f64::from(counts[i]);
                    let got = f64::from(fused.features[row * c + ch]);
                    prop_assert!((got - expected).abs() < 1e-4, "{} vs {}", got, expected);
                }
                row += 1;
            }
        }
    }
}

/// Oracle: Möller–Trumbore against every triangle, `f64`.
fn oracle_ray(vertices: &[f32], faces: &[i64], o: [f64; 3], d: [f64; 3]) -> Option<(f64, i64)> {
    let v = |i: i64| {
        let i = i as usize;
        [
            f64::from(vertices[3 * i]),
            f64::from(vertices[3 * i + 1]),
            f64::from(vertices[3 * i + 2]),
        ]
    };
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let mut best: Option<(f64, i64)> = None;
    for (f, tri) in faces.chunks(3).enumerate() {
        let (a, b, c) = (v(tri[0]), v(tri[1]), v(tri[2]));
        let (e1, e2) = (sub(b, a), sub(c, a));
        let p = cross(d, e2);
        let det = dot(p, e1);
        if det.abs() < 1e-12 {
            continue;
        }
        let s = sub(o, a);
        let (bu, q) = (dot(p, s) / det, cross(s, e1));
        let bv = dot(d, q) / det;
        let t = dot(q, e2) / det;
        if bu >= 0.0 && bv >= 0.0 && bu + bv <= 1.0 && t > 0.0 && best.is_none_or(|(bt, _)| t < bt)
        {
            best = Some((t, i64::try_from(f).unwrap()));
        }
    }
    best
}

/// A seeded linear congruential generator of uniform values in [-1, 1).
fn lcg(seed: u64) -> impl FnMut() -> f64 {
    let mut state = seed;
    move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 33) as f64 / f64::from(1u32 << 31)) * 2.0 - 1.0
    }
}

/// A deterministic pseudo-random soup of 30 triangles (flat index list, no shared vertices) in
/// [-1.5, 1.5]³.
fn triangle_soup(next: &mut impl FnMut() -> f64) -> (Vec<f32>, Vec<i64>) {
    let vertices: Vec<f32> = (0..270).map(|_| (next() * 1.5) as f32).collect();
    (vertices, (0..90_i64).collect())
}

#[test]
fn render_matches_brute_force() {
    let mut next = lcg(12_345);
    let (vertices, faces) = triangle_soup(&mut next);
    let mesh = MeshRaycaster::new(&vertices, &faces).unwrap();
    let k = [20.0, 0.0, 9.5, 0.0, 20.0, 7.5, 0.0, 0.0, 1.0];
    let m = pose(0.3, -0.2, 0.1, [0.1, 0.2, 4.0]);
    let cam = Camera::new(&k, &m, [16, 20]).unwrap();
    let render = mesh.render_depth(&cam).unwrap();
    let (mut hits, mut disagree) = (0, 0);
    for row in 0..16 {
        for col in 0..20 {
            let (o, d) = cam.ray(col as f64, row as f64);
            let i = row * 20 + col;
            match oracle_ray(&vertices, &faces, o, d) {
                Some((t, f)) => {
                    hits += 1;
                    if render.triangle_ids[i] < 0 {
                        disagree += 1;
                        continue;
                    }
                    assert!((f64::from(render.depth[i]) - t).abs() < 1e-3 * t);
                    if render.triangle_ids[i] != f {
                        disagree += 1;
                    }
                }
                None => {
                    if render.triangle_ids[i] >= 0 {
                        disagree += 1;
                    } else {
                        assert!(render.depth[i] == 0.0, "a miss has depth 0");
                    }
                }
            }
        }
    }
    assert!(hits > 40, "only {hits} hits");
    // Edges and near-coincident surfaces may differ between f32 and f64.
    assert!(disagree <= 4, "{disagree} of {hits} disagree");
}

#[test]
fn cast_rays_matches_brute_force() {
    // Rays from scattered origins in random directions.
    let mut next = lcg(987_654);
    let (vertices, faces) = triangle_soup(&mut next);
    let mesh = MeshRaycaster::new(&vertices, &faces).unwrap();
    let n = 3000; // more than one parallel chunk
    let mut origins = Vec::with_capacity(3 * n);
    let mut directions = Vec::with_capacity(3 * n);
    for _ in 0..n {
        origins.extend([
            (next() * 3.0) as f32,
            (next() * 3.0) as f32,
            (next() * 3.0) as f32,
        ]);
        directions.extend([next() as f32, next() as f32, (next() + 1e-3) as f32]);
    }
    let hits = mesh
        .cast_rays(&origins, &directions, f32::INFINITY)
        .unwrap();
    let (mut found, mut disagree) = (0, 0);
    for i in 0..n {
        let o = [0, 1, 2].map(|j| f64::from(origins[3 * i + j]));
        let d = [0, 1, 2].map(|j| f64::from(directions[3 * i + j]));
        match oracle_ray(&vertices, &faces, o, d) {
            Some((t, f)) => {
                found += 1;
                if hits.triangle_ids[i] == f {
                    assert!((f64::from(hits.distances[i]) - t).abs() < 1e-3 * t.max(1.0));
                } else {
                    disagree += 1;
                }
            }
            None => {
                if hits.triangle_ids[i] >= 0 {
                    disagree += 1;
                } else {
                    assert!(hits.distances[i].is_infinite(), "a miss has distance inf");
                }
            }
        }
    }
    assert!(found > 300, "only {found} hits");
    assert!(disagree <= n / 200, "{disagree} of {n} disagree");
    // max_distance cuts the far hits off, keeping the near ones unchanged.
    let near = mesh.cast_rays(&origins, &directions, 1.0).unwrap();
    for i in 0..n {
        if hits.distances[i] <= 1.0 {
            assert_eq!(near.triangle_ids[i], hits.triangle_ids[i]);
        } else {
            assert_eq!(near.triangle_ids[i], -1);
        }
    }
}

#[test]
fn cast_rays_rejects_bad_input() {
    let v = [0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 1.0];
    let mesh = MeshRaycaster::new(&v, &[0, 1, 2]).unwrap();
    let o = [0.0; 6];
    assert!(mesh.cast_rays(&o, &[0.0, 0.0, 1.0], 1.0).is_err());
    assert!(mesh.cast_rays(&o[..4], &[0.0; 4], 1.0).is_err());
    let zero = mesh.cast_rays(&o, &[0.0, 0.0, 1.0, 0.0, 0.0, 0.0], 1.0);
    assert!(zero.unwrap_err().to_string().contains("row 1"));
    assert!(mesh.cast_rays(&o[..3], &[0.0, 0.0, 1.0], 0.0).is_err());
    assert!(mesh.cast_rays(&o[..3], &[0.0, 0.0, 1.0], f32::NAN).is_err());
    assert!(mesh.cast_rays(&o[..3], &[f32::NAN, 0.0, 1.0], 1.0).is_err());
    let empty = mesh.cast_rays(&[], &[], 1.0).unwrap();
    assert!(empty.distances.is_empty());
}

#[test]
fn render_then_project_hides_the_back_surface() {
    // Front 1×1 m square at z = 2, back 10×10 m square at z = 4.
    let vertices = [
        -0.5, -0.5, 2.0, 0.5, -0.5, 2.0, 0.5, 0.5, 2.0, -0.5, 0.5, 2.0, -5.0, -5.0, 4.0, 5.0, -5.0,
        4.0, 5.0, 5.0, 4.0, -5.0, 5.0, 4.0,
    ];
    let faces = [0, 1, 2, 0, 2, 3, 4, 5, 6, 4, 6, 7];
    let mesh = MeshRaycaster::new(&vertices, &faces).unwrap();
    let k = [40.0, 0.0, 39.5, 0.0, 40.0, 29.5, 0.0, 0.0, 1.0];
    let cam = Camera::new(&k, &EYE, [60, 80]).unwrap();
    let render = mesh.render_depth(&cam).unwrap();
    let test = DepthTest {
        depth: Depth::Metres(&render.depth),
        relative_tolerance: 0.05,
        absolute_tolerance: 0.0,
    };
    // Front centre, back centre (hidden), back corner region (visible).
    let points = [0.0, 0.0, 2.0, 0.0, 0.0, 4.0, 2.5, 2.0, 4.0];
    let p = project_points(&points, &cam, Some(&test), 0).unwrap();
    assert_eq!(p.visible, vec![true, false, true]);
    let no_depth = project_points(&points, &cam, None, 0).unwrap();
    assert_eq!(no_depth.visible, vec![true, true, true]);
}

#[test]
fn bad_inputs_are_errors() {
    let k = [40.0, 0.0, 39.5, 0.0, 40.0, 29.5, 0.0, 0.0, 1.0];
    let mut singular = EYE;
    singular[0] = 0.0;
    assert!(Camera::new(&k, &singular, [4, 4]).is_err());
    let mut zero_focal = k;
    zero_focal[4] = 0.0;
    assert!(Camera::new(&zero_focal, &EYE, [4, 4]).is_err());
    let cam = Camera::new(&k, &EYE, [4, 4]).unwrap();
    assert!(project_points(&[0.0, f64::NAN, 1.0], &cam, None, 0).is_err());
    assert!(project_points(&[0.0, 1.0], &cam, None, 0).is_err());
    let depth = [1000_u16; 6];
    let test = DepthTest {
        depth: Depth::Raw {
            values: &depth,
            scale: 1000.0,
        },
        relative_tolerance: 0.25,
        absolute_tolerance: 0.0,
    };
    assert!(project_points(&[0.0, 0.0, 1.0], &cam, Some(&test), 0).is_err());
    assert!(MeshRaycaster::new(&[0.0; 9], &[0, 1, 3]).is_err());
    assert!(MeshRaycaster::new(&[0.0; 9], &[]).is_err());
    assert!(FusionAccumulator::new(4, 0).is_err());
}

#[test]
fn depth_pixels_must_be_finite_and_non_negative() {
    let k = [2.0, 0.0, 2.0, 0.0, 2.0, 2.0, 0.0, 0.0, 1.0];
    let cam = Camera::new(&k, &EYE, [4, 5]).unwrap();
    for bad in [-1.0, f32::NAN, f32::INFINITY] {
        let mut depth = [1.0_f32; 20];
        depth[2 * 5 + 1] = bad;
        let test = DepthTest {
            depth: Depth::Metres(&depth),
            relative_tolerance: 0.1,
            absolute_tolerance: 0.0,
        };
        let err = project_points(&[0.0, 0.0, 1.0], &cam, Some(&test), 0).unwrap_err();
        assert!(err.to_string().contains("(row 2, col 1)"), "{err}");
    }
}

#[test]
fn cast_rays_takes_any_finite_direction_length_and_refuses_huge_coordinates() {
    let v = [-1.0, -1.0, 3.0, 1.0, -1.0, 3.0, 0.0, 1.0, 3.0];
    let mesh = MeshRaycaster::new(&v, &[0, 1, 2]).unwrap();
    for norm in [1e-7_f32, 1e-30, 1.0, 1e30, 1e38] {
        let hits = mesh
            .cast_rays(&[0.0; 3], &[0.0, 0.0, norm], f32::INFINITY)
            .unwrap();
        assert_eq!(hits.triangle_ids, vec![0], "{norm}");
        let expected = f64::from(3.0 / norm);
        assert!(
            (f64::from(hits.distances[0]) / expected - 1.0).abs() < 1e-6,
            "{norm}"
        );
    }
    let huge = [-1e20, -1e20, 3.0, 1e20, -1e20, 3.0, 0.0, 1e20, 3.0];
    let err = MeshRaycaster::new(&huge, &[0, 1, 2]).unwrap_err();
    assert!(err.to_string().contains("row 0"), "{err}");
    let err = mesh
        .cast_rays(&[0.0, 0.0, 1e19], &[0.0, 0.0, 1.0], 1.0)
        .unwrap_err();
    assert!(err.to_string().starts_with("origins"), "{err}");
}
