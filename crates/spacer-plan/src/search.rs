//! A* (and Dijkstra) over the angular lattice, in position mode (state = cell) or SE(2) mode
//! (state = cell and heading, with a maximum heading change per step).
//!
//! The search works on flat arrays: per-state `g` costs and parents, a closed flag, and for
//! each heading an edge template of linear cell offsets and weights (metres of the move inside
//! each cell), so an edge cost is a short dot product with the cell costs. Heap entries are
//! integer keys; nothing is allocated per expansion.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::time::Instant;

use crate::lattice::walk_segment;
use crate::{CostGrid, Error, Lattice, Result};

/// The state space searched.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LatticeMode {
    /// State = cell; from every cell all N moves are allowed.
    Position,
    /// State = (cell, heading of the last move); a move may change heading by at most
    /// `max_heading_change` heading steps (of `2*pi/N` each).
    Se2 {
        /// Maximum change of heading index per move.
        max_heading_change: u32,
        /// The start's heading index, or `None` to leave it free.
        start_heading: Option<u32>,
    },
}

/// The heuristic used by the search.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heuristic {
    /// Euclidean distance to the goal times the smallest cost per metre (A*).
    Euclidean,
    /// No heuristic (Dijkstra), for cross-checks.
    Zero,
}

/// Planner settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlannerConfig {
    /// Number of headings N (40 in the paper; 8 and 16 are the usual alternatives).
    pub n_headings: usize,
    /// Step length delta in cells; `None` picks the smallest step at which the N headings
    /// give distinct moves (1 for 8 headings, 2 for 16, 5 for 40).
    pub step_cells: Option<u32>,
    /// Extra cost per metre of path, added to the costmap integral (0 by default).
    pub cost_per_m: f64,
    /// Position or SE(2) search.
    pub mode: LatticeMode,
    /// A* or Dijkstra.
    pub heuristic: Heuristic,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            n_headings: 40,
            step_cells: None,
            cost_per_m: 0.0,
            mode: LatticeMode::Position,
            heuristic: Heuristic::Euclidean,
        }
    }
}

impl PlannerConfig {
    /// 8 headings, step 1: the classic 8-connected grid with the geometric edge cost
    /// `(c_a + c_b) / 2 * length`.
    pub fn eight_connected() -> Self {
        Self {
            n_headings: 8,
            step_cells: Some(1),
            ..Self::default()
        }
    }

    /// The paper's planner: 40 headings at the default step (5 cells).
    pub fn paper() -> Self {
        Self::default()
    }
}

/// Search statistics.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SearchStats {
    /// States taken off the heap and expanded.
    pub expanded: u64,
    /// Heap pushes.
    pub pushed: u64,
    /// Wall time of the search in seconds.
    pub elapsed_s: f64,
}

/// A path found by the planner.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedPath {
    /// The lattice vertices `(x, y)` from start to goal; consecutive vertices are joined by
    /// straight segments (lattice moves, or the final goal connection).
    pub cells: Vec<(usize, usize)>,
    /// Heading index of the move arriving at each vertex in SE(2) mode (the start's entry is
    /// its heading; a goal reached by the goal connection gets the heading nearest to that
    /// segment's direction); empty in position mode.
    pub headings: Vec<u32>,
    /// Total cost: costmap integral plus `cost_per_m` times length.
    pub cost: f64,
    /// Length of the polyline in metres.
    pub length_m: f64,
    /// Search statistics.
    pub stats: SearchStats,
}

/// The result of a query: a path, or the documented "no path" outcome.
#[derive(Debug, Clone, PartialEq)]
pub enum PlanOutcome {
    /// An optimal path.
    Found(PlannedPath),
    /// Every state reachable from the start was expanded without reaching the goal.
    Unreachable(SearchStats),
}

impl PlanOutcome {
    /// The path, if one was found.
    pub fn path(&self) -> Option<&PlannedPath> {
        match self {
            Self::Found(p) => Some(p),
            Self::Unreachable(_) => None,
        }
    }

    /// Consumes the outcome, returning the path if one was found.
    pub fn into_path(self) -> Option<PlannedPath> {
        match self {
            Self::Found(p) => Some(p),
            Self::Unreachable(_) => None,
        }
    }

    /// The search statistics.
    pub fn stats(&self) -> SearchStats {
        match self {
            Self::Found(p) => p.stats,
            Self::Unreachable(s) => *s,
        }
    }
}

/// A heap key packed into one integer: `f` bits (high 64), the top 32 bits of `h` (ties: deeper
/// states first), then the state index (low 32). Non-negative `f64`s order like their bits,
/// so comparing keys compares `(f, h, state)`; the heap pops the smallest key.
fn heap_key(f: f64, h: f64, state: u32) -> Reverse<u128> {
    Reverse(
        (u128::from(f.to_bits()) << 64) | (u128::from(h.to_bits() >> 32) << 32) | u128::from(state),
    )
}

/// The state index of a heap key.
fn key_state(key: Reverse<u128>) -> usize {
    (key.0 & 0xFFFF_FFFF) as usize
}

const NO_PARENT: u32 = u32::MAX;

/// Safety factor on the heuristic so that floating-point rounding of edge sums can never
/// make it inconsistent.
const HEURISTIC_SHRINK: f64 = 1.0 - 1e-9;

/// A reusable planner: holds the lattice and the search buffers, so repeated queries on grids
/// of one size allocate nothing.
#[derive(Debug, Clone)]
pub struct Planner {
    cfg: PlannerConfig,
    lattice: Lattice,
    // Edge templates for the current grid width.
    template_width: usize,
    tmpl_start: Vec<usize>,
    tmpl_offset: Vec<isize>,
    tmpl_weight: Vec<f64>,
    move_extra: Vec<f64>,
    // Search buffers.
    cell_cost: Vec<f64>,
    g: Vec<f64>,
    parent: Vec<u32>,
    closed: Vec<bool>,
    heap: BinaryHeap<Reverse<u128>>,
}

impl Planner {
    /// A planner for `cfg`; errors on an invalid lattice or a negative / non-finite
    /// `cost_per_m`.
    pub fn new(cfg: &PlannerConfig) -> Result<Self> {
        if !(cfg.cost_per_m.is_finite() && cfg.cost_per_m >= 0.0) {
            return Err(Error::InvalidConfig {
                reason: format!(
                    "cost_per_m = {} must be a finite number >= 0",
                    cfg.cost_per_m
                ),
            });
        }
        let lattice = Lattice::new(cfg.n_headings, cfg.step_cells)?;
        if let LatticeMode::Se2 {
            start_heading: Some(h),
            ..
        } = cfg.mode
        {
            if h as usize >= cfg.n_headings {
                return Err(Error::InvalidConfig {
                    reason: format!(
                        "start heading {h} is not below the number of headings {}",
                        cfg.n_headings
                    ),
                });
            }
        }
        Ok(Self {
            cfg: *cfg,
            lattice,
            template_width: 0,
            tmpl_start: Vec::new(),
            tmpl_offset: Vec::new(),
            tmpl_weight: Vec::new(),
            move_extra: Vec::new(),
            cell_cost: Vec::new(),
            g: Vec::new(),
            parent: Vec::new(),
            closed: Vec::new(),
            heap: BinaryHeap::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PlannerConfig {
        &self.cfg
    }

    /// The lattice.
    pub fn lattice(&self) -> &Lattice {
        &self.lattice
    }

    fn prepare(&mut self, grid: &CostGrid) {
        let width = grid.width();
        let cell_m = grid.cell_size_m();
        if self.template_width != width || self.tmpl_start.is_empty() {
            self.tmpl_start.clear();
            self.tmpl_offset.clear();
            self.tmpl_weight.clear();
            self.move_extra.clear();
            self.tmpl_start.push(0);
            for m in self.lattice.moves() {
                for &(cx, cy, len) in &m.cells {
                    self.tmpl_offset
                        .push(cy as isize * width as isize + cx as isize);
                    self.tmpl_weight.push(len * cell_m);
                }
                self.tmpl_start.push(self.tmpl_offset.len());
                self.move_extra.push(0.0);
            }
            self.template_width = width;
        }
        // Weights and per-metre terms depend on the cell size: refresh them every time.
        let mut t = 0;
        for (k, m) in self.lattice.moves().iter().enumerate() {
            for &(_, _, len) in &m.cells {
                self.tmpl_weight[t] = len * cell_m;
                t += 1;
            }
            self.move_extra[k] = self.cfg.cost_per_m * m.length_cells * cell_m;
        }
        self.cell_cost.clear();
        self.cell_cost
            .extend(grid.costs().iter().map(|&c| f64::from(c)));
        let n_states = self.n_states(grid);
        self.g.clear();
        self.g.resize(n_states, f64::INFINITY);
        self.parent.clear();
        self.parent.resize(n_states, NO_PARENT);
        self.closed.clear();
        self.closed.resize(n_states, false);
        self.heap.clear();
    }

    fn n_headings_per_state(&self) -> usize {
        match self.cfg.mode {
            LatticeMode::Position => 1,
            LatticeMode::Se2 { .. } => self.lattice.n_headings(),
        }
    }

    fn n_states(&self, grid: &CostGrid) -> usize {
        grid.width() * grid.height() * self.n_headings_per_state()
    }

    /// Plans from `start` to `goal` (`(x, y)` = (column, row)) on `grid`.
    ///
    /// Errors when start or goal lies outside the grid or on an impassable cell, or the state
    /// space exceeds `u32` indices; an unreachable goal is [`PlanOutcome::Unreachable`].
    pub fn plan(
        &mut self,
        grid: &CostGrid,
        start: (usize, usize),
        goal: (usize, usize),
    ) -> Result<PlanOutcome> {
        let t0 = Instant::now();
        for (what, (x, y)) in [("start", start), ("goal", goal)] {
            if !grid.contains(x, y) {
                return Err(Error::OutOfBounds {
                    what,
                    x,
                    y,
                    width: grid.width(),
                    height: grid.height(),
                });
            }
            if grid.is_impassable(x, y) {
                return Err(Error::Impassable { what, x, y });
            }
        }
        if self.n_states(grid) >= NO_PARENT as usize {
            return Err(Error::InvalidConfig {
                reason: format!(
                    "{}x{} cells with {} states per cell exceed 2^32 states; use position mode or a smaller map",
                    grid.width(),
                    grid.height(),
                    self.n_headings_per_state()
                ),
            });
        }
        self.prepare(grid);
        let mut stats = SearchStats::default();
        let found = match self.cfg.mode {
            LatticeMode::Position => self.search_position(grid, start, goal, &mut stats),
            LatticeMode::Se2 {
                max_heading_change,
                start_heading,
            } => self.search_se2(
                grid,
                start,
                goal,
                max_heading_change,
                start_heading,
                &mut stats,
            ),
        };
        let outcome = match found {
            None => {
                stats.elapsed_s = t0.elapsed().as_secs_f64();
                PlanOutcome::Unreachable(stats)
            }
            Some(goal_state) => {
                let per = self.n_headings_per_state();
                let mut states = Vec::new();
                let mut s = goal_state;
                while s != NO_PARENT {
                    states.push(s as usize);
                    s = self.parent[s as usize];
                }
                states.reverse();
                let w = grid.width();
                let cells: Vec<(usize, usize)> = states
                    .iter()
                    .map(|&s| ((s / per) % w, (s / per) / w))
                    .collect();
                let headings = if per > 1 {
                    states.iter().map(|&s| (s % per) as u32).collect()
                } else {
                    Vec::new()
                };
                let length_cells: f64 = cells
                    .windows(2)
                    .map(|p| {
                        let dx = p[1].0 as f64 - p[0].0 as f64;
                        let dy = p[1].1 as f64 - p[0].1 as f64;
                        dx.hypot(dy)
                    })
                    // A fold from +0.0: `sum` of no moves (start = goal) is -0.0.
                    .fold(0.0, |acc, d| acc + d);
                stats.elapsed_s = t0.elapsed().as_secs_f64();
                PlanOutcome::Found(PlannedPath {
                    cells,
                    headings,
                    cost: self.g[goal_state as usize],
                    length_m: length_cells * grid.cell_size_m(),
                    stats,
                })
            }
        };
        Ok(outcome)
    }

    /// Heuristic factor: cost per cell of straight-line distance (scaled down by
    /// [`HEURISTIC_SHRINK`]).
    fn heuristic_per_cell(&self, grid: &CostGrid) -> f64 {
        match self.cfg.heuristic {
            Heuristic::Zero => 0.0,
            Heuristic::Euclidean => {
                let c_min = f64::from(grid.min_passable_cost().unwrap_or(0.0));
                (c_min + self.cfg.cost_per_m) * grid.cell_size_m() * HEURISTIC_SHRINK
            }
        }
    }

    /// The exact cost of the straight goal connection from `(x, y)` to the goal.
    fn segment_cost(
        &self,
        width: usize,
        from: (usize, usize),
        to: (usize, usize),
        cell_m: f64,
    ) -> f64 {
        let mut integral = 0.0;
        walk_segment(
            from.0 as i64,
            from.1 as i64,
            to.0 as i64,
            to.1 as i64,
            |cx, cy, len| {
                integral += self.cell_cost[cy as usize * width + cx as usize] * len;
            },
        );
        let dx = to.0 as f64 - from.0 as f64;
        let dy = to.1 as f64 - from.1 as f64;
        (integral + self.cfg.cost_per_m * dx.hypot(dy)) * cell_m
    }

    fn search_position(
        &mut self,
        grid: &CostGrid,
        start: (usize, usize),
        goal: (usize, usize),
        stats: &mut SearchStats,
    ) -> Option<u32> {
        let w = grid.width();
        let (wi, hi) = (w as isize, grid.height() as isize);
        let cell_m = grid.cell_size_m();
        let hk = self.heuristic_per_cell(grid);
        let (gx, gy) = (goal.0 as f64, goal.1 as f64);
        let step = f64::from(self.lattice.step_cells());
        let connect_r2 = step * step;
        let start_s = start.1 * w + start.0;
        let goal_s = goal.1 * w + goal.0;
        let moves: Vec<(isize, isize)> = self
            .lattice
            .moves()
            .iter()
            .map(|m| (m.dx as isize, m.dy as isize))
            .collect();
        let h_of = |x: isize, y: isize| hk * (x as f64 - gx).hypot(y as f64 - gy);
        self.g[start_s] = 0.0;
        let h0 = h_of(start.0 as isize, start.1 as isize);
        self.heap.push(heap_key(h0, h0, start_s as u32));
        stats.pushed += 1;
        while let Some(e) = self.heap.pop() {
            let u = key_state(e);
            if self.closed[u] {
                continue;
            }
            self.closed[u] = true;
            stats.expanded += 1;
            if u == goal_s {
                return Some(u as u32);
            }
            let gu = self.g[u];
            let (ux, uy) = ((u % w) as isize, (u / w) as isize);
            for (k, &(dx, dy)) in moves.iter().enumerate() {
                let (vx, vy) = (ux + dx, uy + dy);
                if vx < 0 || vy < 0 || vx >= wi || vy >= hi {
                    continue;
                }
                let v = (vy * wi + vx) as usize;
                if self.closed[v] {
                    continue;
                }
                let mut c = self.move_extra[k];
                let (a, b) = (self.tmpl_start[k], self.tmpl_start[k + 1]);
                for (&off, &wt) in self.tmpl_offset[a..b].iter().zip(&self.tmpl_weight[a..b]) {
                    c += wt * self.cell_cost[(u as isize + off) as usize];
                }
                let gv = gu + c;
                // `gv < g[v]` is false for +inf (impassable) and NaN-free by construction.
                if gv < self.g[v] {
                    self.g[v] = gv;
                    self.parent[v] = u as u32;
                    let h = h_of(vx, vy);
                    self.heap.push(heap_key(gv + h, h, v as u32));
                    stats.pushed += 1;
                }
            }
            // Goal connection: a straight segment from any vertex within one step of the goal.
            let (ddx, ddy) = (ux as f64 - gx, uy as f64 - gy);
            if ddx * ddx + ddy * ddy <= connect_r2 && !self.closed[goal_s] {
                let c = self.segment_cost(w, (ux as usize, uy as usize), goal, cell_m);
                let gv = gu + c;
                if gv < self.g[goal_s] {
                    self.g[goal_s] = gv;
                    self.parent[goal_s] = u as u32;
                    self.heap.push(heap_key(gv, 0.0, goal_s as u32));
                    stats.pushed += 1;
                }
            }
        }
        None
    }

    #[allow(clippy::too_many_arguments)]
    fn search_se2(
        &mut self,
        grid: &CostGrid,
        start: (usize, usize),
        goal: (usize, usize),
        max_change: u32,
        start_heading: Option<u32>,
        stats: &mut SearchStats,
    ) -> Option<u32> {
        let n = self.lattice.n_headings();
        let w = grid.width();
        let (wi, hi) = (w as isize, grid.height() as isize);
        let cell_m = grid.cell_size_m();
        let hk = self.heuristic_per_cell(grid);
        let (gx, gy) = (goal.0 as f64, goal.1 as f64);
        let step = f64::from(self.lattice.step_cells());
        let connect_r2 = step * step;
        let start_cell = start.1 * w + start.0;
        let goal_cell = goal.1 * w + goal.0;
        let moves: Vec<(isize, isize)> = self
            .lattice
            .moves()
            .iter()
            .map(|m| (m.dx as isize, m.dy as isize))
            .collect();
        let heading_step = std::f64::consts::TAU / n as f64;
        // Allowed heading changes, in increasing order: -m..=m, or all N once when 2m+1 >= N.
        let m = max_change as usize;
        let changes: Vec<usize> = if 2 * m + 1 >= n {
            (0..n).collect()
        } else {
            (0..=2 * m).map(|d| (n + d - m) % n).collect()
        };
        let max_turn_rad = if 2 * m + 1 >= n {
            f64::INFINITY
        } else {
            max_change as f64 * heading_step + 1e-9
        };
        let h_of = |x: isize, y: isize| hk * (x as f64 - gx).hypot(y as f64 - gy);
        let h0 = h_of(start.0 as isize, start.1 as isize);
        let seed: Vec<usize> = match start_heading {
            Some(k) => vec![k as usize],
            None => (0..n).collect(),
        };
        for k in seed {
            let s = start_cell * n + k;
            self.g[s] = 0.0;
            self.heap.push(heap_key(h0, h0, s as u32));
            stats.pushed += 1;
        }
        while let Some(e) = self.heap.pop() {
            let s = key_state(e);
            if self.closed[s] {
                continue;
            }
            self.closed[s] = true;
            stats.expanded += 1;
            let u = s / n;
            let ku = s % n;
            if u == goal_cell {
                return Some(s as u32);
            }
            let gu = self.g[s];
            let (ux, uy) = ((u % w) as isize, (u / w) as isize);
            for &d in &changes {
                let k = (ku + d) % n;
                let (dx, dy) = moves[k];
                let (vx, vy) = (ux + dx, uy + dy);
                if vx < 0 || vy < 0 || vx >= wi || vy >= hi {
                    continue;
                }
                let v = ((vy * wi + vx) as usize) * n + k;
                if self.closed[v] {
                    continue;
                }
                let mut c = self.move_extra[k];
                let (a, b) = (self.tmpl_start[k], self.tmpl_start[k + 1]);
                for (&off, &wt) in self.tmpl_offset[a..b].iter().zip(&self.tmpl_weight[a..b]) {
                    c += wt * self.cell_cost[(u as isize + off) as usize];
                }
                let gv = gu + c;
                if gv < self.g[v] {
                    self.g[v] = gv;
                    self.parent[v] = s as u32;
                    let h = h_of(vx, vy);
                    self.heap.push(heap_key(gv + h, h, v as u32));
                    stats.pushed += 1;
                }
            }
            let (ddx, ddy) = (gx - ux as f64, gy - uy as f64);
            if ddx * ddx + ddy * ddy <= connect_r2 && u != goal_cell {
                let phi = ddy.atan2(ddx);
                let theta = ku as f64 * heading_step;
                let turn = (phi - theta + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                if turn.abs() <= max_turn_rad {
                    let k_goal = ((phi.rem_euclid(std::f64::consts::TAU) / heading_step).round()
                        as usize)
                        % n;
                    let v = goal_cell * n + k_goal;
                    if !self.closed[v] {
                        let c = self.segment_cost(w, (ux as usize, uy as usize), goal, cell_m);
                        let gv = gu + c;
                        if gv < self.g[v] {
                            self.g[v] = gv;
                            self.parent[v] = s as u32;
                            self.heap.push(heap_key(gv, 0.0, v as u32));
                            stats.pushed += 1;
                        }
                    }
                }
            }
        }
        None
    }
}

/// Plans one query with a fresh [`Planner`]; see [`Planner::plan`].
pub fn plan(
    grid: &CostGrid,
    start: (usize, usize),
    goal: (usize, usize),
    cfg: &PlannerConfig,
) -> Result<PlanOutcome> {
    Planner::new(cfg)?.plan(grid, start, goal)
}
