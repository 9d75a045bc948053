//! Integration tests of spacer-plan, one module per area.

// Random maps shared by the property tests.
mod strategies;

// Loading, saving and validating cost grids.
mod grid_io;
// Lattice edge costs and planner behaviour.
mod search;
// Golden costs from scikit-image's route_through_array.
mod golden;
// Hausdorff distance, path cost and regrets.
mod metrics;
// Laws: A* equals Dijkstra, regrets are non-negative, Hausdorff is symmetric.
mod properties;
