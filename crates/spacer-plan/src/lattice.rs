//! The angular lattice: N headings, each a straight move from a cell centre to the nearest
//! cell centre at step length delta, and the exact integral of a piecewise-constant costmap
//! along a straight segment (walking the grid lines it crosses).

use crate::{Error, Result};

/// The largest step length searched for a default step and accepted in a configuration.
pub const MAX_STEP_CELLS: u32 = 64;

/// Calls `visit(cx, cy, length_cells)` for every cell that the straight segment from the
/// centre of cell `(x0, y0)` to the centre of cell `(x1, y1)` passes through with positive
/// length, in order from `(x0, y0)` to `(x1, y1)`. Lengths are in cells and sum to the
/// segment's length.
///
/// Cell `(x, y)` is the square `[x - 1/2, x + 1/2] x [y - 1/2, y + 1/2]`. The segment crosses the
/// vertical grid lines at parameters `t = (2i + 1) / (2|dx|)` and the horizontal ones at
/// `t = (2j + 1) / (2|dy|)`; the two sequences are merged by comparing `(2i + 1)|dy|` with
/// `(2j + 1)|dx|` in integers, so crossings through a cell corner are detected exactly and the
/// two cells that only touch the segment at that corner get no length. The only rounding is
/// in the final `t * length` products (about 1e-16 relative).
pub fn walk_segment(x0: i64, y0: i64, x1: i64, y1: i64, mut visit: impl FnMut(i64, i64, f64)) {
    let (dx, dy) = (x1 - x0, y1 - y0);
    if dx == 0 && dy == 0 {
        return;
    }
    let (ax, ay) = (dx.abs(), dy.abs());
    let (sx, sy) = (dx.signum(), dy.signum());
    let length = ((dx * dx + dy * dy) as f64).sqrt();
    let (mut i, mut j) = (0i64, 0i64);
    let (mut cx, mut cy) = (x0, y0);
    let mut t_prev = 0.0f64;
    loop {
        // 0: next crossing is a vertical line, 1: horizontal, 2: both (a corner).
        let which = match (i < ax, j < ay) {
            (false, false) => break,
            (true, false) => 0,
            (false, true) => 1,
            (true, true) => match ((2 * i + 1) * ay).cmp(&((2 * j + 1) * ax)) {
                std::cmp::Ordering::Less => 0,
                std::cmp::Ordering::Greater => 1,
                std::cmp::Ordering::Equal => 2,
            },
        };
        let t = if which == 1 {
            (2 * j + 1) as f64 / (2 * ay) as f64
        } else {
            (2 * i + 1) as f64 / (2 * ax) as f64
        };
        visit(cx, cy, (t - t_prev) * length);
        t_prev = t;
        if which != 1 {
            cx += sx;
            i += 1;
        }
        if which != 0 {
            cy += sy;
            j += 1;
        }
    }
    visit(cx, cy, (1.0 - t_prev) * length);
}

/// One lattice move: the cell offset, its heading and the cells it passes through.
#[derive(Debug, Clone, PartialEq)]
pub struct LatticeMove {
    /// Column offset.
    pub dx: i32,
    /// Row offset.
    pub dy: i32,
    /// The nominal heading `2*pi*k/N` in radians, measured from +x (columns) towards +y (rows).
    pub heading_rad: f64,
    /// Length of the move in cells.
    pub length_cells: f64,
    /// `(dx, dy, length_cells)` of every cell the move passes through, relative to its start.
    pub cells: Vec<(i32, i32, f64)>,
}

/// The N-heading lattice.
#[derive(Debug, Clone, PartialEq)]
pub struct Lattice {
    step_cells: u32,
    moves: Vec<LatticeMove>,
}

fn offsets(n_headings: usize, step_cells: u32) -> Vec<(i32, i32)> {
    (0..n_headings)
        .map(|k| {
            let theta = std::f64::consts::TAU * k as f64 / n_headings as f64;
            let r = f64::from(step_cells);
            (
                (r * theta.cos()).round() as i32,
                (r * theta.sin()).round() as i32,
            )
        })
        .collect()
}

fn all_distinct(moves: &[(i32, i32)]) -> bool {
    let mut sorted = moves.to_vec();
    sorted.sort_unstable();
    sorted.windows(2).all(|w| w[0] != w[1]) && !moves.contains(&(0, 0))
}

impl Lattice {
    /// The smallest step length (cells) at which the N headings give N distinct moves:
    /// 1 for 8 headings, 2 for 16, 5 for 40.
    pub fn default_step_cells(n_headings: usize) -> Result<u32> {
        (1..=MAX_STEP_CELLS)
            .find(|&d| all_distinct(&offsets(n_headings, d)))
            .ok_or_else(|| Error::InvalidConfig {
                reason: format!(
                    "{n_headings} headings need a step longer than {MAX_STEP_CELLS} cells; use fewer headings"
                ),
            })
    }

    /// The lattice with `n_headings` headings (at least 4) and step `step_cells` (`None`: the
    /// default). Errors when two headings round to the same move.
    pub fn new(n_headings: usize, step_cells: Option<u32>) -> Result<Self> {
        if !(4..=1024).contains(&n_headings) {
            return Err(Error::InvalidConfig {
                reason: format!(
                    "{n_headings} headings: use between 4 and 1024 (8, 16 or 40 usual)"
                ),
            });
        }
        let step_cells = match step_cells {
            Some(d) if d == 0 || d > MAX_STEP_CELLS => {
                return Err(Error::InvalidConfig {
                    reason: format!("step {d} cells: use 1 to {MAX_STEP_CELLS}"),
                })
            }
            Some(d) => d,
            None => Self::default_step_cells(n_headings)?,
        };
        let offs = offsets(n_headings, step_cells);
        if !all_distinct(&offs) {
            return Err(Error::InvalidConfig {
                reason: format!(
                    "with {n_headings} headings a step of {step_cells} cells gives repeated moves; use a step of at least {} cells",
                    Self::default_step_cells(n_headings)?
                ),
            });
        }
        let moves = offs
            .iter()
            .enumerate()
            .map(|(k, &(dx, dy))| {
                let mut cells = Vec::new();
                walk_segment(0, 0, i64::from(dx), i64::from(dy), |cx, cy, len| {
                    cells.push((cx as i32, cy as i32, len));
                });
                LatticeMove {
                    dx,
                    dy,
                    heading_rad: std::f64::consts::TAU * k as f64 / n_headings as f64,
                    length_cells: f64::from(dx * dx + dy * dy).sqrt(),
                    cells,
                }
            })
            .collect();
        Ok(Self { step_cells, moves })
    }

    /// Number of headings N.
    pub fn n_headings(&self) -> usize {
        self.moves.len()
    }

    /// The step length delta in cells.
    pub fn step_cells(&self) -> u32 {
        self.step_cells
    }

    /// The moves, heading `k` at index `k`.
    pub fn moves(&self) -> &[LatticeMove] {
        &self.moves
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cells(x1: i64, y1: i64) -> Vec<(i64, i64, f64)> {
        let mut out = Vec::new();
        walk_segment(0, 0, x1, y1, |x, y, l| out.push((x, y, l)));
        out
    }

    #[test]
    fn axis_and_diagonal_moves_split_in_halves() {
        assert_eq!(cells(1, 0), vec![(0, 0, 0.5), (1, 0, 0.5)]);
        let d = cells(-1, 1);
        assert_eq!(d.len(), 2);
        assert_eq!((d[0].0, d[0].1, d[1].0, d[1].1), (0, 0, -1, 1));
        assert!((d[0].2 - std::f64::consts::SQRT_2 / 2.0).abs() < 1e-15);
    }

    #[test]
    fn knight_move_cells() {
        // (2, 1): x lines at t = 1/4, 3/4; y line at t = 1/2.
        let c = cells(2, 1);
        let l = 5f64.sqrt();
        let expect = [(0, 0, 0.25), (1, 0, 0.25), (1, 1, 0.25), (2, 1, 0.25)];
        assert_eq!(c.len(), 4);
        for (got, want) in c.iter().zip(expect) {
            assert_eq!((got.0, got.1), (want.0, want.1));
            assert!((got.2 - want.2 * l).abs() < 1e-14);
        }
    }

    #[test]
    fn default_steps() {
        assert_eq!(Lattice::default_step_cells(8).ok(), Some(1));
        assert_eq!(Lattice::default_step_cells(16).ok(), Some(2));
        assert_eq!(Lattice::default_step_cells(40).ok(), Some(5));
        assert!(Lattice::new(40, Some(2)).is_err());
        assert!(Lattice::new(3, None).is_err());
    }
}
