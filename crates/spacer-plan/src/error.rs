//! The crate's error type: bad grids, bad files, bad planner settings and bad queries.

use std::path::PathBuf;

/// Everything that can go wrong in spacer-plan. An unreachable goal is not an error: it is
/// [`crate::PlanOutcome::Unreachable`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be written atomically.
    #[error(transparent)]
    Write(#[from] spacer_io::Error),
    /// The grid has no cells.
    #[error("cost grid is empty ({width}x{height}); a costmap needs at least one cell")]
    EmptyGrid {
        /// Width in cells.
        width: usize,
        /// Height in cells.
        height: usize,
    },
    /// The number of costs does not match width * height.
    #[error("cost grid has {len} costs but {width}x{height} = {expected} cells")]
    SizeMismatch {
        /// Width in cells.
        width: usize,
        /// Height in cells.
        height: usize,
        /// width * height.
        expected: usize,
        /// Number of values given.
        len: usize,
    },
    /// A cost is NaN.
    #[error("cost at cell ({x}, {y}) is NaN; costs must be numbers >= 0 (use +inf or the impassable mask for obstacles)")]
    NanCost {
        /// Column.
        x: usize,
        /// Row.
        y: usize,
    },
    /// A cost is negative (or -inf).
    #[error("cost at cell ({x}, {y}) is negative ({value}); costs must be >= 0")]
    NegativeCost {
        /// Column.
        x: usize,
        /// Row.
        y: usize,
        /// The value found.
        value: f32,
    },
    /// The cell size is not a positive finite number.
    #[error("cell size {cell_size_m} m is invalid; it must be a positive finite number of metres")]
    InvalidCellSize {
        /// The value given.
        cell_size_m: f64,
    },
    /// The planner configuration is invalid.
    #[error("invalid planner configuration: {reason}")]
    InvalidConfig {
        /// What is wrong and what to do.
        reason: String,
    },
    /// A query cell (start, goal or path cell) lies outside the grid.
    #[error("{what} ({x}, {y}) lies outside the {width}x{height} grid (x is the column, y the row, both from 0)")]
    OutOfBounds {
        /// "start", "goal" or "path cell".
        what: &'static str,
        /// Column.
        x: usize,
        /// Row.
        y: usize,
        /// Grid width.
        width: usize,
        /// Grid height.
        height: usize,
    },
    /// The start or goal lies on an impassable cell.
    #[error("{what} ({x}, {y}) lies on an impassable cell; choose a passable cell")]
    Impassable {
        /// "start" or "goal".
        what: &'static str,
        /// Column.
        x: usize,
        /// Row.
        y: usize,
    },
    /// A path is empty.
    #[error("{what} is empty; a path needs at least one cell")]
    EmptyPath {
        /// Which path.
        what: &'static str,
    },
    /// Two grids that must have the same shape do not.
    #[error("grids differ in shape: {a_width}x{a_height} vs {b_width}x{b_height}")]
    ShapeMismatch {
        /// First width.
        a_width: usize,
        /// First height.
        a_height: usize,
        /// Second width.
        b_width: usize,
        /// Second height.
        b_height: usize,
    },
    /// Reading or writing a file failed.
    #[error("cannot access {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file exists but its contents are not a valid costmap.
    #[error("{path} is not a valid costmap file: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Decoding or encoding a PNG failed.
    #[error("png error for {path}: {source}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: image::ImageError,
    },
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;
