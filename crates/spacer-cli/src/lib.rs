//! The operator's tool behind the `spacer` binary: costmaps from an image and a preference
//! context, planned paths, exports for robot stacks, strength elicitation and the click-to-prefer
//! web UI (`spacer serve`). See `docs/CLI.md`.
#![deny(missing_docs)]

mod allocator;
mod demo;
mod elicit;
mod engine;
mod error;
mod example;
mod export;
mod imageio;
mod methods;
mod planner;
mod precision;
mod render;
mod report;
mod server;

pub use allocator::keep_freed_memory;
pub use demo::{
    default_example_manifest, overlay_of, path_json_bytes, plan_on_image, plan_on_prepared_image,
    run_demo, write_example, DemoOutputs, PathFile, PlanRequest, PlanRun,
};
pub use elicit::{ElicitConfig, Elicitation, Pick};
pub use engine::{CostmapMethod, Engine, PathPlanner, PlannedPath, PreparedImage, Progress};
pub use error::{Error, Result};
pub use example::{build_example, Example, ExampleConfig, ExampleTerrain};
pub use export::{
    check_outputs, costmap_files, nav2_costs, png16_bytes, write_all_atomic, write_atomic,
    write_costmap, write_costmaps, ExportConfig, NAV2_INSCRIBED, NAV2_LETHAL, NAV2_UNKNOWN,
};
pub use imageio::{check_jpeg_structure, decode_image, load_context, load_image};
pub use methods::{
    anchor_beta, build_engine, parse_anchor_beta, EngineOptions, MethodChoice, NearestPatchMethod,
    RefineFlags,
};
pub use planner::{LatticePlanner, DEFAULT_COST_PER_M};
pub use precision::{PrecisionChoice, PrecisionFlag};
pub use render::{png_bytes_rgb, render_overlay, OverlayConfig};
pub use report::{error_report, exit_status};
pub use server::{
    start_server, ServeConfig, ServeLimits, ServerHandle, StoreLimits, MAX_UPLOAD_BYTES,
};

// Named through the crate root inside the crate.
pub(crate) use export::write_costmap_bytes;
pub(crate) use imageio::read_file_limited;
