//! The context-level inverse: terrain costs, up to an additive constant per connected
//! component, from a set of scaled preferences over terrain ids.
//!
//! Each pair `k` asks for a gap `g_k = gap_from_strength(alpha_k)` between `h[other]` and
//! `h[preferred]`. The costs solve the weighted least squares problem
//! `min_h sum_k w_k (h[other_k] - h[preferred_k] - g_k)^2` on the comparison graph (a graph
//! Laplacian system, solved per connected component with the mean of each component fixed at
//! zero), or, optionally, the Bradley-Terry maximum-likelihood problem with fractional wins
//! `(1 + alpha) / 2` (Newton's method started from the least-squares solution).

use std::collections::BTreeMap;

use crate::context::{PreferenceContext, ScaledPreference};
use crate::{BradleyTerry, Error, Result, MAX_STRENGTH};

/// How pairs are weighted in the least squares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PairWeighting {
    /// Every pair counts the same.
    #[default]
    Uniform,
    /// Weight `p (1 - p)` with `p = (1 + alpha) / 2`: the inverse variance of the log-odds of
    /// an observed win rate, so near-certain (and clamped) strengths count less. This is the
    /// maximum-likelihood problem linearised at the data.
    Fisher,
}

/// Which estimator the inverse uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InferenceMethod {
    /// Weighted least squares on the gaps (closed form).
    #[default]
    LeastSquares,
    /// Bradley-Terry maximum likelihood with fractional wins (iterative; agrees with
    /// `choix.ilsr_pairwise_dense`).
    MaximumLikelihood,
}

/// Configuration of [`infer_costs`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InferenceConfig {
    /// The estimator.
    pub method: InferenceMethod,
    /// Pair weights for [`InferenceMethod::LeastSquares`].
    pub weighting: PairWeighting,
    /// Also map the costs into [0, 1] ([`CostEstimate::unit_costs`]).
    pub map_to_unit: bool,
    /// Maximum Newton iterations for [`InferenceMethod::MaximumLikelihood`].
    pub max_iterations: usize,
    /// Newton stops when the largest update of a cost is below this.
    pub tolerance: f64,
}

impl Default for InferenceConfig {
    fn default() -> Self {
        Self {
            method: InferenceMethod::LeastSquares,
            weighting: PairWeighting::Uniform,
            map_to_unit: false,
            max_iterations: 100,
            tolerance: 1e-12,
        }
    }
}

/// How well the fitted costs explain one pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairResidual {
    /// Index of the pair in the input.
    pub pair_index: usize,
    /// Terrain id of the preferred side.
    pub preferred_terrain: u32,
    /// Terrain id of the other side.
    pub other_terrain: u32,
    /// The gap the strength asks for, `gap_from_strength(alpha)`.
    pub target_gap: f64,
    /// The fitted `h[other] - h[preferred]`.
    pub fitted_gap: f64,
    /// `fitted_gap - target_gap`.
    pub residual: f64,
    /// The pair states a strict preference (`alpha > 0`) that the fitted costs do not keep
    /// (`fitted_gap <= 0`).
    pub order_violated: bool,
}

/// A contradictory ordering: terrains `t0 < t1 < ... < tn < t0` (with at least one strict step,
/// ties `alpha = 0` counting as `<=` in both directions), witnessed by the listed pairs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OrderingCycle {
    /// The terrains around the cycle, starting at the strict step's preferred side.
    pub terrains: Vec<u32>,
    /// The pair behind each step: `pairs[i]` links `terrains[i]` to `terrains[(i + 1) % n]`.
    pub pairs: Vec<usize>,
}

/// The result of [`infer_costs`].
#[derive(Debug, Clone, PartialEq)]
pub struct CostEstimate {
    /// Terrain ids, ascending.
    pub terrains: Vec<u32>,
    /// Cost of each terrain in `terrains`, in cost units (gaps divided by beta); determined up
    /// to an additive constant per component, fixed so each component's mean is zero.
    pub costs: Vec<f64>,
    /// Index into `components` of each terrain in `terrains`.
    pub component_of: Vec<usize>,
    /// Connected components of the comparison graph, each sorted, ordered by their smallest id.
    /// More than one means the costs of different components cannot be compared.
    pub components: Vec<Vec<u32>>,
    /// One entry per input pair, in input order.
    pub residuals: Vec<PairResidual>,
    /// Contradictory orderings, one witness per strongly connected set of terrains.
    pub cycles: Vec<OrderingCycle>,
    /// Root mean square of the residuals.
    pub rms_residual: f64,
    /// Largest absolute residual.
    pub max_abs_residual: f64,
    /// With [`InferenceConfig::map_to_unit`]: costs mapped into [0, 1], per component shifted
    /// so its cheapest terrain costs 0 and, only if its range exceeds 1, scaled by
    /// `unit_scales[component]` (< 1) so it ends at 1.
    pub unit_costs: Option<Vec<f64>>,
    /// The scale applied to each component by the unit mapping (1 = gaps kept exactly).
    pub unit_scales: Option<Vec<f64>>,
}

impl CostEstimate {
    /// The estimated cost of a terrain id, if it appeared in the pairs.
    pub fn cost_of(&self, terrain: u32) -> Option<f64> {
        let idx = self.terrains.binary_search(&terrain).ok()?;
        self.costs.get(idx).copied()
    }

    /// The unit-mapped cost of a terrain id (needs [`InferenceConfig::map_to_unit`]).
    pub fn unit_cost_of(&self, terrain: u32) -> Option<f64> {
        let idx = self.terrains.binary_search(&terrain).ok()?;
        self.unit_costs.as_ref()?.get(idx).copied()
    }

    /// Whether all terrains are in one component (so all costs are comparable).
    pub fn is_connected(&self) -> bool {
        self.components.len() <= 1
    }

    /// Whether the stated orderings contain no cycle.
    pub fn is_acyclic(&self) -> bool {
        self.cycles.is_empty()
    }
}

impl PreferenceContext {
    /// The context-level inverse over this context's pairs (see [`infer_costs`]).
    pub fn infer_costs(&self, bt: &BradleyTerry, config: &InferenceConfig) -> Result<CostEstimate> {
        infer_costs(&self.pairs, bt, config)
    }
}

/// One comparison in node indices.
#[derive(Debug, Clone, Copy)]
struct Edge {
    preferred: usize,
    other: usize,
    strength: f64,
    gap: f64,
}

/// Infers terrain costs from `pairs` (each with both terrain ids) under the model `bt`.
///
/// Errors when there are no pairs, a terrain id is missing, a strength is not finite or
/// outside [0, 1], beta is invalid, or the maximum-likelihood iteration does not converge.
pub fn infer_costs(
    pairs: &[ScaledPreference],
    bt: &BradleyTerry,
    config: &InferenceConfig,
) -> Result<CostEstimate> {
    bt.validate()?;
    if !(config.tolerance.is_finite() && config.tolerance > 0.0) {
        return Err(Error::InvalidConfig {
            reason: format!("tolerance {} must be finite and > 0", config.tolerance),
        });
    }
    if pairs.is_empty() {
        return Err(Error::NoPairs);
    }
    let (terrains, edges) = comparison_graph(pairs, bt)?;
    let n = terrains.len();

    let (component_of, n_components) = connected_components(n, &edges);
    let mut components: Vec<Vec<u32>> = vec![Vec::new(); n_components];
    for (node, &c) in component_of.iter().enumerate() {
        components[c].push(terrains[node]);
    }

    let weights: Vec<f64> = edges
        .iter()
        .map(|e| match config.weighting {
            PairWeighting::Uniform => 1.0,
            PairWeighting::Fisher => {
                let s = e.strength.min(MAX_STRENGTH);
                (1.0 - s * s) / 4.0
            }
        })
        .collect();
    let mut costs = solve_least_squares(n, &edges, &weights, &component_of, n_components);
    if config.method == InferenceMethod::MaximumLikelihood {
        costs = maximum_likelihood(
            n,
            &edges,
            f64::from(bt.beta),
            costs,
            &component_of,
            n_components,
            config,
        )?;
    }

    let residuals = pair_residuals(&edges, &costs, &terrains);
    let rms_residual = (residuals
        .iter()
        .map(|r| r.residual * r.residual)
        .sum::<f64>()
        / residuals.len() as f64)
        .sqrt();
    let max_abs_residual = residuals
        .iter()
        .map(|r| r.residual.abs())
        .fold(0.0, f64::max);
    let cycles = ordering_cycles(n, &edges)
        .into_iter()
        .map(|(nodes, pairs)| OrderingCycle {
            terrains: nodes.into_iter().map(|v| terrains[v]).collect(),
            pairs,
        })
        .collect();

    let (unit_costs, unit_scales) = if config.map_to_unit {
        let (u, s) = map_to_unit(&costs, &component_of, n_components);
        (Some(u), Some(s))
    } else {
        (None, None)
    };

    Ok(CostEstimate {
        terrains,
        costs,
        component_of,
        components,
        residuals,
        cycles,
        rms_residual,
        max_abs_residual,
        unit_costs,
        unit_scales,
    })
}

/// The comparison graph of `pairs`: the terrain ids, ascending (node `i` is `terrains[i]`),
/// and one edge per pair, in input order, with its gap under `bt`. Errors on a missing
/// terrain id or a strength outside [0, 1].
fn comparison_graph(
    pairs: &[ScaledPreference],
    bt: &BradleyTerry,
) -> Result<(Vec<u32>, Vec<Edge>)> {
    // Terrain ids -> dense node indices, ascending.
    let mut node_of: BTreeMap<u32, usize> = BTreeMap::new();
    for (index, pair) in pairs.iter().enumerate() {
        let preferred = pair.preferred_terrain.ok_or(Error::MissingTerrainId {
            index,
            field: "preferred_terrain",
        })?;
        let other = pair.other_terrain.ok_or(Error::MissingTerrainId {
            index,
            field: "other_terrain",
        })?;
        if !pair.strength.is_finite() || !(0.0..=1.0).contains(&pair.strength) {
            return Err(Error::InvalidPair {
                index,
                field: "strength",
                reason: format!("{} is not a finite number in [0, 1]", pair.strength),
            });
        }
        node_of.insert(preferred, 0);
        node_of.insert(other, 0);
    }
    for (idx, slot) in node_of.values_mut().enumerate() {
        *slot = idx;
    }
    let terrains: Vec<u32> = node_of.keys().copied().collect();
    let edges = pairs
        .iter()
        .map(|pair| {
            // Both ids were checked above.
            let preferred = pair
                .preferred_terrain
                .and_then(|t| node_of.get(&t).copied());
            let other = pair.other_terrain.and_then(|t| node_of.get(&t).copied());
            let strength = f64::from(pair.strength);
            Edge {
                preferred: preferred.unwrap_or(0),
                other: other.unwrap_or(0),
                strength,
                gap: bt.gap_from_strength_f64(strength),
            }
        })
        .collect();
    Ok((terrains, edges))
}

/// The residual of every edge under `costs`, in input order.
fn pair_residuals(edges: &[Edge], costs: &[f64], terrains: &[u32]) -> Vec<PairResidual> {
    edges
        .iter()
        .enumerate()
        .map(|(pair_index, e)| {
            let fitted_gap = costs[e.other] - costs[e.preferred];
            PairResidual {
                pair_index,
                preferred_terrain: terrains[e.preferred],
                other_terrain: terrains[e.other],
                target_gap: e.gap,
                fitted_gap,
                residual: fitted_gap - e.gap,
                order_violated: e.strength > 0.0 && fitted_gap <= 0.0,
            }
        })
        .collect()
}

/// Labels connected components (ignoring direction), numbered in order of their smallest node.
fn connected_components(n: usize, edges: &[Edge]) -> (Vec<usize>, usize) {
    let mut adjacency = vec![Vec::new(); n];
    for e in edges {
        adjacency[e.preferred].push(e.other);
        adjacency[e.other].push(e.preferred);
    }
    let mut component = vec![usize::MAX; n];
    let mut count = 0;
    for start in 0..n {
        if component[start] != usize::MAX {
            continue;
        }
        component[start] = count;
        let mut stack = vec![start];
        while let Some(v) = stack.pop() {
            for &w in &adjacency[v] {
                if component[w] == usize::MAX {
                    component[w] = count;
                    stack.push(w);
                }
            }
        }
        count += 1;
    }
    (component, count)
}

/// Nodes of each component, ascending.
fn members(component_of: &[usize], n_components: usize) -> Vec<Vec<usize>> {
    let mut members = vec![Vec::new(); n_components];
    for (node, &c) in component_of.iter().enumerate() {
        members[c].push(node);
    }
    members
}

/// Solves the weighted Laplacian system per component, with each component's mean at zero.
fn solve_least_squares(
    n: usize,
    edges: &[Edge],
    weights: &[f64],
    component_of: &[usize],
    n_components: usize,
) -> Vec<f64> {
    let targets: Vec<f64> = edges.iter().map(|e| e.gap).collect();
    solve_laplacian(n, edges, weights, &targets, component_of, n_components)
}

/// Solves `L x = b` where `L` is the weighted Laplacian of `edges` and
/// `b[other] += w t`, `b[preferred] -= w t` for each edge with target `t`; the normal equations
/// of `min sum w (x[other] - x[preferred] - t)^2`. Each component's mean is set to zero.
fn solve_laplacian(
    n: usize,
    edges: &[Edge],
    weights: &[f64],
    targets: &[f64],
    component_of: &[usize],
    n_components: usize,
) -> Vec<f64> {
    let mut x = vec![0.0; n];
    let groups = members(component_of, n_components);
    let mut local = vec![0usize; n];
    for group in &groups {
        for (i, &node) in group.iter().enumerate() {
            local[node] = i;
        }
    }
    for (c, group) in groups.iter().enumerate() {
        let m = group.len();
        if m < 2 {
            continue;
        }
        // Reduced system: the first node of the component is anchored at 0.
        let size = m - 1;
        let mut a = vec![0.0; size * size];
        let mut b = vec![0.0; size];
        for ((e, &w), &t) in edges.iter().zip(weights).zip(targets) {
            if component_of[e.preferred] != c || e.preferred == e.other {
                continue;
            }
            let (p, o) = (local[e.preferred], local[e.other]);
            // Unknowns are local indices 1..m, stored at index - 1.
            for (row, sign) in [(o, 1.0), (p, -1.0)] {
                if row == 0 {
                    continue;
                }
                b[row - 1] += sign * w * t;
            }
            if p != 0 {
                a[(p - 1) * size + (p - 1)] += w;
            }
            if o != 0 {
                a[(o - 1) * size + (o - 1)] += w;
            }
            if p != 0 && o != 0 {
                a[(p - 1) * size + (o - 1)] -= w;
                a[(o - 1) * size + (p - 1)] -= w;
            }
        }
        let solution = solve_dense(size, &mut a, &mut b);
        let mut values = vec![0.0; m];
        values[1..].copy_from_slice(&solution);
        let mean = values.iter().sum::<f64>() / m as f64;
        for (i, &node) in group.iter().enumerate() {
            x[node] = values[i] - mean;
        }
    }
    x
}

/// Gaussian elimination with partial pivoting on a dense `size x size` row-major system.
/// The reduced Laplacian of a connected graph with positive weights is positive definite, so
/// pivots are nonzero; a vanishing pivot (a weight underflow) leaves that unknown at zero.
fn solve_dense(size: usize, a: &mut [f64], b: &mut [f64]) -> Vec<f64> {
    for col in 0..size {
        let pivot_row = (col..size)
            .max_by(|&i, &j| a[i * size + col].abs().total_cmp(&a[j * size + col].abs()))
            .unwrap_or(col);
        if pivot_row != col {
            for k in 0..size {
                a.swap(col * size + k, pivot_row * size + k);
            }
            b.swap(col, pivot_row);
        }
        let pivot = a[col * size + col];
        if pivot.abs() < f64::MIN_POSITIVE {
            continue;
        }
        for row in col + 1..size {
            let factor = a[row * size + col] / pivot;
            if factor == 0.0 {
                continue;
            }
            for k in col..size {
                a[row * size + k] -= factor * a[col * size + k];
            }
            b[row] -= factor * b[col];
        }
    }
    let mut x = vec![0.0; size];
    for row in (0..size).rev() {
        let pivot = a[row * size + row];
        if pivot.abs() < f64::MIN_POSITIVE {
            continue;
        }
        let tail: f64 = (row + 1..size).map(|k| a[row * size + k] * x[k]).sum();
        x[row] = (b[row] - tail) / pivot;
    }
    x
}

/// `log(sigmoid(z))`, stable for large |z|.
fn log_sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        -(-z).exp().ln_1p()
    } else {
        z - z.exp().ln_1p()
    }
}

/// `sigmoid(z)`.
fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// Bradley-Terry maximum likelihood with fractional wins `p = (1 + alpha) / 2` for the
/// preferred side: maximises `sum p log s(beta d) + (1 - p) log s(-beta d)`, `d = h_o - h_p`,
/// by damped Newton steps (the Hessian is a weighted Laplacian).
fn maximum_likelihood(
    n: usize,
    edges: &[Edge],
    beta: f64,
    start: Vec<f64>,
    component_of: &[usize],
    n_components: usize,
    config: &InferenceConfig,
) -> Result<Vec<f64>> {
    let wins: Vec<f64> = edges
        .iter()
        .map(|e| (1.0 + e.strength.min(MAX_STRENGTH)) / 2.0)
        .collect();
    let log_likelihood = |h: &[f64]| -> f64 {
        edges
            .iter()
            .zip(&wins)
            .map(|(e, &p)| {
                let z = beta * (h[e.other] - h[e.preferred]);
                p * log_sigmoid(z) + (1.0 - p) * log_sigmoid(-z)
            })
            .sum()
    };
    let mut h = start;
    let mut current = log_likelihood(&h);
    for _ in 0..config.max_iterations {
        // Newton step: with z = beta d, the score for edge k is beta (p - s(z)) and the curvature
        // beta^2 s(z)(1 - s(z)); the step solves the Laplacian system with targets
        // (p - s) / (beta s (1 - s)) in gap units.
        let mut weights = Vec::with_capacity(edges.len());
        let mut targets = Vec::with_capacity(edges.len());
        for (e, &p) in edges.iter().zip(&wins) {
            let s = sigmoid(beta * (h[e.other] - h[e.preferred]));
            let curvature = (s * (1.0 - s)).max(1e-300);
            weights.push(beta * beta * curvature);
            targets.push((p - s) / (beta * curvature));
        }
        let step = solve_laplacian(n, edges, &weights, &targets, component_of, n_components);
        let mut scale = 1.0;
        let mut accepted = false;
        for _ in 0..60 {
            let trial: Vec<f64> = h.iter().zip(&step).map(|(a, d)| a + scale * d).collect();
            let value = log_likelihood(&trial);
            if value >= current - 1e-15 * current.abs() {
                h = trial;
                current = value;
                accepted = true;
                break;
            }
            scale *= 0.5;
        }
        let largest = step.iter().fold(0.0f64, |m, d| m.max((scale * d).abs()));
        if !accepted || largest < config.tolerance {
            return Ok(h);
        }
    }
    Err(Error::NotConverged {
        iterations: config.max_iterations,
    })
}

/// Per component: shift so the minimum is 0; if the range then exceeds 1, scale it into [0, 1].
fn map_to_unit(costs: &[f64], component_of: &[usize], n_components: usize) -> (Vec<f64>, Vec<f64>) {
    let mut low = vec![f64::INFINITY; n_components];
    let mut high = vec![f64::NEG_INFINITY; n_components];
    for (&cost, &c) in costs.iter().zip(component_of) {
        low[c] = low[c].min(cost);
        high[c] = high[c].max(cost);
    }
    let scales: Vec<f64> = low
        .iter()
        .zip(&high)
        .map(|(&lo, &hi)| if hi - lo > 1.0 { 1.0 / (hi - lo) } else { 1.0 })
        .collect();
    let unit = costs
        .iter()
        .zip(component_of)
        .map(|(&cost, &c)| ((cost - low[c]) * scales[c]).clamp(0.0, 1.0))
        .collect();
    (unit, scales)
}

/// Finds contradictory orderings: strongly connected sets of the graph with an arc
/// `preferred -> other` for every pair and also `other -> preferred` for ties (`alpha = 0`),
/// that contain a strict arc. Returns one witness cycle (nodes, pair indices) per such set.
fn ordering_cycles(n: usize, edges: &[Edge]) -> Vec<(Vec<usize>, Vec<usize>)> {
    // Arcs as (to, pair index), sorted for determinism.
    let mut arcs: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
    for (k, e) in edges.iter().enumerate() {
        arcs[e.preferred].push((e.other, k));
        if e.strength == 0.0 {
            arcs[e.other].push((e.preferred, k));
        }
    }
    for list in &mut arcs {
        list.sort_unstable();
    }
    let scc = strongly_connected(n, &arcs);
    let mut found_in = vec![false; n];
    let mut cycles = Vec::new();
    for (k, e) in edges.iter().enumerate() {
        let component = scc[e.preferred];
        if e.strength <= 0.0 || scc[e.other] != component || found_in[component] {
            continue;
        }
        found_in[component] = true;
        if e.preferred == e.other {
            cycles.push((vec![e.preferred], vec![k]));
            continue;
        }
        // Shortest path other -> preferred inside the component (BFS), closing the cycle.
        let mut previous: Vec<Option<(usize, usize)>> = vec![None; n];
        let mut seen = vec![false; n];
        let mut queue = std::collections::VecDeque::from([e.other]);
        seen[e.other] = true;
        while let Some(v) = queue.pop_front() {
            if v == e.preferred {
                break;
            }
            for &(w, pair) in &arcs[v] {
                if !seen[w] && scc[w] == component {
                    seen[w] = true;
                    previous[w] = Some((v, pair));
                    queue.push_back(w);
                }
            }
        }
        let mut path_nodes = Vec::new();
        let mut path_pairs = Vec::new();
        let mut v = e.preferred;
        while v != e.other {
            let Some((u, pair)) = previous[v] else { break };
            path_nodes.push(u);
            path_pairs.push(pair);
            v = u;
        }
        path_nodes.reverse();
        path_pairs.reverse();
        let mut nodes = vec![e.preferred];
        nodes.extend(path_nodes);
        let mut pairs = vec![k];
        pairs.extend(path_pairs);
        cycles.push((nodes, pairs));
    }
    cycles
}

/// Strongly connected components (iterative Tarjan); returns the component of each node.
fn strongly_connected(n: usize, arcs: &[Vec<(usize, usize)>]) -> Vec<usize> {
    let mut index = vec![usize::MAX; n];
    let mut low = vec![0usize; n];
    let mut on_stack = vec![false; n];
    let mut stack = Vec::new();
    let mut component = vec![usize::MAX; n];
    let mut next_index = 0;
    let mut next_component = 0;
    for root in 0..n {
        if index[root] != usize::MAX {
            continue;
        }
        // Call stack of (node, next arc position).
        let mut calls = vec![(root, 0usize)];
        index[root] = next_index;
        low[root] = next_index;
        next_index += 1;
        stack.push(root);
        on_stack[root] = true;
        while let Some(&mut (v, ref mut pos)) = calls.last_mut() {
            if let Some(&(w, _)) = arcs[v].get(*pos) {
                *pos += 1;
                if index[w] == usize::MAX {
                    index[w] = next_index;
                    low[w] = next_index;
                    next_index += 1;
                    stack.push(w);
                    on_stack[w] = true;
                    calls.push((w, 0));
                } else if on_stack[w] {
                    low[v] = low[v].min(index[w]);
                }
                continue;
            }
            calls.pop();
            if let Some(&(parent, _)) = calls.last() {
                low[parent] = low[parent].min(low[v]);
            }
            if low[v] == index[v] {
                while let Some(w) = stack.pop() {
                    on_stack[w] = false;
                    component[w] = next_component;
                    if w == v {
                        break;
                    }
                }
                next_component += 1;
            }
        }
    }
    component
}
