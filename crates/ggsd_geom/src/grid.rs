//! A uniform neighbour grid: the one spatial index shared by normal estimation, VCCS and
//! Euclidean clustering.
//!
//! Points are binned into cubic cells of a fixed edge (relative to the cloud's minimum corner, so
//! georeferenced coordinates work), the rows sorted by cell (a CSR layout) and the occupied cells
//! hashed with [`KeyMap`]. A radius query visits the `(2r + 1)³` cells around the query's cell;
//! choosing the cell edge close to the query radius makes that 27 cells. Built once, then shared
//! read-only across threads; every query visits candidates in ascending row order within a cell,
//! so results never depend on the thread count.

use rayon::prelude::*;

use crate::error::{GeomError, Result};
use crate::hash::KeyMap;
use crate::parallel;
use crate::voxel::{pack, COORD_MAX, COORD_MIN};

/// Largest relative cell index per axis (the packable span).
const SPAN: i64 = COORD_MAX - COORD_MIN;

/// Cell-sorted rows of a point cloud with a hash from cell to its rows.
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    origin: [f64; 3],
    inv_cell: f64,
    cell: f64,
    /// Largest occupied relative cell index per axis (the bounding box is `0..=top`).
    top: [i64; 3],
    cells: KeyMap,
    /// `starts[c]..starts[c + 1]` are the positions in `rows` of cell `c`'s points.
    starts: Vec<u32>,
    /// Point rows sorted by (cell key, row).
    rows: Vec<u32>,
    /// The points of `rows`, in the same order: a query scans memory sequentially instead of
    /// gathering scattered rows (the difference is 2× on room scans).
    sorted: Vec<[f32; 3]>,
}

/// Packs a relative cell index, `None` outside the grid.
#[inline]
fn key_of(c: [i64; 3]) -> Option<u64> {
    if c.iter().any(|v| !(0..=SPAN).contains(v)) {
        return None;
    }
    pack(0, c[0] + COORD_MIN, c[1] + COORD_MIN, c[2] + COORD_MIN)
}

impl Grid {
    /// Bins `points` (`(N, 3)` row-major, finite, `N < u32::MAX`) into cells of edge `cell`.
    pub(crate) fn new(name: &'static str, points: &[f32], cell: f64) -> Result<Self> {
        let n = points.len() / 3;
        if n >= u32::MAX as usize {
            return Err(GeomError::value(
                name,
                format!("must have fewer than {} rows, got {n}", u32::MAX),
            ));
        }
        let mut origin = [f64::INFINITY; 3];
        let mut upper = [f64::NEG_INFINITY; 3];
        for p in points.chunks_exact(3) {
            for a in 0..3 {
                origin[a] = origin[a].min(f64::from(p[a]));
                upper[a] = upper[a].max(f64::from(p[a]));
            }
        }
        if n == 0 {
            origin = [0.0; 3];
            upper = [0.0; 3];
        }
        let inv_cell = 1.0 / cell;
        let extent = (0..3).map(|a| upper[a] - origin[a]).fold(0.0, f64::max);
        if (extent * inv_cell).floor() > SPAN as f64 {
            return Err(GeomError::value(
                name,
                format!(
                    "spans {extent:.1} m, more than {SPAN} search cells of {cell} m; \
                     use a larger radius or split the cloud"
                ),
            ));
        }
        let mut grid = Self {
            origin,
            inv_cell,
            cell,
            top: [0; 3],
            cells: KeyMap::with_capacity(0),
            starts: vec![0],
            rows: Vec::new(),
            sorted: Vec::new(),
        };
        grid.top = [0, 1, 2].map(|a| ((upper[a] - origin[a]) * inv_cell).floor() as i64);
        let mut keyed: Vec<(u64, u32)> = parallel::install(|| {
            points
                .par_chunks_exact(3)
                .enumerate()
                .map(|(i, p)| {
                    let key = key_of(grid.cell_of(p)).unwrap_or(u64::MAX);
                    (key, i as u32)
                })
                .collect()
        });
        parallel::install(|| keyed.par_sort_unstable());
        let mut unique = Vec::new();
        let mut starts = Vec::new();
        for (pos, &(key, _)) in keyed.iter().enumerate() {
            if unique.last() != Some(&key) {
                unique.push(key);
                starts.push(pos as u32);
            }
        }
        starts.push(keyed.len() as u32);
        grid.cells = KeyMap::from_keys(&unique);
        grid.starts = starts;
        grid.sorted = keyed
            .iter()
            .map(|&(_, row)| {
                let i = 3 * row as usize;
                [points[i], points[i + 1], points[i + 2]]
            })
            .collect();
        grid.rows = keyed.into_iter().map(|(_, row)| row).collect();
        Ok(grid)
    }

    /// Point rows in cell order: visiting queries in this order keeps the cells they touch in
    /// cache (consecutive queries share most of their cells).
    pub(crate) fn order(&self) -> &[u32] {
        &self.rows
    }

    /// Relative cell index of a point (may be outside the grid for foreign query points).
    #[inline]
    pub(crate) fn cell_of(&self, p: &[f32]) -> [i64; 3] {
        let c = |a: usize| ((f64::from(p[a]) - self.origin[a]) * self.inv_cell).floor() as i64;
        [c(0), c(1), c(2)]
    }

    /// Calls `visit(row, point)` for the rows binned in relative cell `c` (none when unoccupied
    /// or outside the grid), in ascending row order.
    #[inline]
    fn visit_cell(&self, c: [i64; 3], visit: &mut impl FnMut(u32, &[f32; 3])) {
        if let Some(cell) = key_of(c).and_then(|k| self.cells.get(k)) {
            let cell = cell as usize;
            let range = self.starts[cell] as usize..self.starts[cell + 1] as usize;
            for (&row, q) in self.rows[range.clone()].iter().zip(&self.sorted[range]) {
                visit(row, q);
            }
        }
    }

    /// Calls `visit(row)` for every row in the cells within Chebyshev distance `reach` of the
    /// query's cell (a superset of the rows within `reach · cell` metres of `p`).
    #[inline]
    pub(crate) fn for_each_near(
        &self,
        p: &[f32],
        reach: i64,
        mut visit: impl FnMut(u32, &[f32; 3]),
    ) {
        let c = self.cell_of(p);
        for dz in -reach..=reach {
            for dy in -reach..=reach {
                for dx in -reach..=reach {
                    self.visit_cell([c[0] + dx, c[1] + dy, c[2] + dz], &mut visit);
                }
            }
        }
    }

    /// Calls `visit(row)` for every row in the cells that overlap the axis-aligned box
    /// `[p − radius, p + radius]` (a superset of the rows within `radius` metres of `p`).
    #[inline]
    pub(crate) fn for_each_in_box(
        &self,
        p: &[f32],
        radius: f64,
        mut visit: impl FnMut(u32, &[f32; 3]),
    ) {
        let range = |a: usize| {
            let x = f64::from(p[a]) - self.origin[a];
            (
                ((x - radius) * self.inv_cell).floor() as i64,
                ((x + radius) * self.inv_cell).floor() as i64,
            )
        };
        let (rx, ry, rz) = (range(0), range(1), range(2));
        for z in rz.0..=rz.1 {
            for y in ry.0..=ry.1 {
                for x in rx.0..=rx.1 {
                    self.visit_cell([x, y, z], &mut visit);
                }
            }
        }
    }

    /// Calls `visit(row, point)` for the rows in the occupied region's cells at Chebyshev
    /// distance exactly `k` from cell `c` (the shell clipped to the grid's bounding box).
    fn for_each_in_shell(&self, c: [i64; 3], k: i64, mut visit: impl FnMut(u32, &[f32; 3])) {
        let lo = |a: usize| (c[a] - k).max(0);
        let hi = |a: usize| (c[a] + k).min(self.top[a]);
        for z in lo(2)..=hi(2) {
            for y in lo(1)..=hi(1) {
                if (z - c[2]).abs() == k || (y - c[1]).abs() == k {
                    for x in lo(0)..=hi(0) {
                        self.visit_cell([x, y, z], &mut visit);
                    }
                } else {
                    for x in [c[0] - k, c[0] + k] {
                        if (0..=self.top[0]).contains(&x) {
                            self.visit_cell([x, y, z], &mut visit);
                        }
                    }
                }
            }
        }
    }

    /// The nearest row to `p` (ties: the smaller row), or `None` when the grid is empty.
    /// Searches shells of cells outwards, clipped to the occupied bounding box, until no closer
    /// row can exist.
    pub(crate) fn nearest(&self, p: &[f32]) -> Option<u32> {
        if self.rows.is_empty() {
            return None;
        }
        let c = self.cell_of(p);
        // Shells closer than `first` miss the bounding box; beyond `last` every cell was seen.
        let first = (0..3)
            .map(|a| (-c[a]).max(c[a] - self.top[a]).max(0))
            .max()
            .unwrap_or(0);
        let last = (0..3)
            .map(|a| c[a].abs().max((c[a] - self.top[a]).abs()))
            .max()
            .unwrap_or(0);
        let mut best: Option<(f64, u32)> = None;
        for k in first..=last {
            self.for_each_in_shell(c, k, |row, q| {
                let d = crate::normals::dist2(p, q);
                if best.is_none_or(|(bd, br)| d.total_cmp(&bd).then(row.cmp(&br)).is_lt()) {
                    best = Some((d, row));
                }
            });
            if let Some((d, _)) = best {
                // Every point outside the visited shells is more than k·cell away.
                let covered = k as f64 * self.cell;
                if d <= covered * covered {
                    break;
                }
            }
        }
        best.map(|(_, row)| row)
    }
}

#[cfg(test)]
mod tests {
    use super::Grid;

    #[test]
    fn finds_neighbours_and_nearest() {
        let points: Vec<f32> = (0..1000)
            .flat_map(|i| {
                let t = i as f32;
                [
                    (t * 0.37).sin() * 3.0,
                    (t * 0.11).cos() * 2.0,
                    (t * 0.07).sin(),
                ]
            })
            .collect();
        let grid = Grid::new("points", &points, 0.3).unwrap();
        let q = [0.1f32, 0.2, 0.0];
        let d2 = |r: u32| {
            let p = &points[3 * r as usize..3 * r as usize + 3];
            (0..3).map(|a| f64::from(p[a] - q[a]).powi(2)).sum::<f64>()
        };
        let brute = (0..1000u32)
            .min_by(|&a, &b| d2(a).total_cmp(&d2(b)).then(a.cmp(&b)))
            .unwrap();
        assert_eq!(grid.nearest(&q), Some(brute));
        let mut near = Vec::new();
        grid.for_each_near(&q, 1, |r, _| {
            if d2(r) < 0.09 {
                near.push(r);
            }
        });
        near.sort_unstable();
        let expected: Vec<u32> = (0..1000u32).filter(|&r| d2(r) < 0.09).collect();
        assert_eq!(near, expected);
        // Far outside the grid: the shells are clipped to the occupied box.
        let far = [100.0f32, -100.0, 100.0];
        let d2far = |r: u32| {
            let p = &points[3 * r as usize..3 * r as usize + 3];
            (0..3)
                .map(|a| f64::from(p[a] - far[a]).powi(2))
                .sum::<f64>()
        };
        let brute = (0..1000u32)
            .min_by(|&a, &b| d2far(a).total_cmp(&d2far(b)).then(a.cmp(&b)))
            .unwrap();
        assert_eq!(grid.nearest(&far), Some(brute));
    }
}
