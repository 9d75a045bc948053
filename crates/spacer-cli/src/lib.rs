//! The operator's tool behind the `spacer` binary: costmaps from an image and a preference
//! context, planned paths, exports for robot stacks, strength elicitation and the click-to-prefer
//! web UI (`spacer serve`). See `docs/CLI.md`.
#![deny(missing_docs)]

mod demo;
mod elicit;
mod engine;
mod error;
mod example;
mod export;
mod methods;
mod planner;
mod raster;
mod render;
mod server;

pub use demo::{
    default_example_manifest, load_manifest, overlay_of, plan_on_image, run_demo, write_example,
    write_path_json, DemoOutputs, ExampleManifest, PathFile, PlanRequest, PlanRun,
};
pub use elicit::{ElicitConfig, Elicitation, Pick};
pub use engine::{
    cell_to_pixel, check_dimensions, decode_image, default_anchor_candidates,
    default_checkpoint_candidates, find_default_anchor, find_default_checkpoint, load_image,
    pixel_to_cell, CostmapMethod, Engine, PathPlanner, PlannedPath, Progress, MAX_IMAGE_PIXELS,
    MAX_IMAGE_SIDE,
};
pub use error::{Error, Result};
pub use example::{build_example, Example, ExampleConfig, ExampleTerrain};
pub use export::{
    map_server_yaml, nav2_costs, npy_f32_bytes, npy_u8_bytes, occupancy_percent, pgm_bytes,
    png16_bytes, write_atomic, write_costmap, write_costmap_bytes, ExportConfig, ExportFormat,
    NAV2_FREE, NAV2_INSCRIBED, NAV2_LETHAL, NAV2_MAX_GRADED, NAV2_UNKNOWN,
};
pub use methods::{
    build_engine, AnchorMethod, EngineOptions, MethodChoice, NearestPatchMethod, RefineFlags,
    SpacerMethod, MULTISCALE_ABOVE_PX,
};
pub use planner::{cost_grid, LatticePlanner, DEFAULT_COST_PER_M};
pub use raster::CostRaster;
pub use render::{
    blend_costmap, colorize, cost_color, draw_polyline, fill_disc, png_bytes_rgb, png_bytes_rgba,
    render_overlay, OverlayConfig,
};
pub use server::{start_server, ServeConfig, ServerHandle, MAX_JSON_BYTES, MAX_UPLOAD_BYTES};
