//! The shipped example (`data/examples/demo/`) and the demo run on it: costmap, planned path,
//! overlay and path JSON, as `cargo xtask demo` and `spacer demo` write them.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use spacer_prefs::PreferenceContext;

use crate::engine::{cell_to_pixel, pixel_to_cell, Engine, PlannedPath, PreparedImage, Progress};
use crate::export::write_atomic;
use crate::imageio::{load_context, load_image};
use crate::render::{colorize, png_bytes_rgb, png_bytes_rgba, render_overlay, OverlayConfig};
use crate::{build_example, Error, ExampleConfig, Result};
use spacer_model::Costmap;

/// The example's description file, `example.json`, beside its image and context.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ExampleManifest {
    /// Format version (1).
    pub version: u32,
    /// The image, relative to the manifest.
    pub image: PathBuf,
    /// The preference context, relative to the manifest.
    pub prefs: PathBuf,
    /// Start pixel `[x, y]` of the demo plan.
    pub start: [u32; 2],
    /// Goal pixel `[x, y]`.
    pub goal: [u32; 2],
    /// Metres per pixel.
    pub resolution_m: f64,
    /// How the image was made.
    pub made_by: String,
}

/// Writes the example (image, context, manifest) into `dir`, deterministically from `cfg`.
pub fn write_example(dir: &Path, cfg: &ExampleConfig) -> Result<Vec<PathBuf>> {
    let example = build_example(cfg);
    let image_path = dir.join("terrain.png");
    let prefs_path = dir.join("prefs.json");
    let manifest_path = dir.join("example.json");
    write_atomic(&image_path, &png_bytes_rgb(&example.image)?)?;
    example.context.save_atomic(&prefs_path)?;
    let manifest = ExampleManifest {
        version: 1,
        image: PathBuf::from("terrain.png"),
        prefs: PathBuf::from("prefs.json"),
        start: [example.start_px.0, example.start_px.1],
        goal: [example.goal_px.0, example.goal_px.1],
        resolution_m: 0.1,
        made_by: format!(
            "spacer make-example --seed {} --width {} --height {} (procedural textures in crates/spacer-cli/src/example.rs)",
            cfg.seed, cfg.width, cfg.height
        ),
    };
    let text = serde_json::to_string_pretty(&manifest).map_err(|source| Error::Json {
        what: "example.json",
        source,
    })?;
    write_atomic(&manifest_path, format!("{text}\n").as_bytes())?;
    Ok(vec![image_path, prefs_path, manifest_path])
}

/// Reads an `example.json`.
pub(crate) fn load_manifest(path: &Path) -> Result<ExampleManifest> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io("read", path, e))?;
    let manifest: ExampleManifest = serde_json::from_str(&text).map_err(|e| {
        Error::invalid(
            path.display().to_string(),
            format!("malformed example manifest: {e}"),
        )
    })?;
    if manifest.version != 1 {
        return Err(Error::invalid(
            path.display().to_string(),
            format!("version {} is not supported (1 is)", manifest.version),
        ));
    }
    Ok(manifest)
}

/// The path JSON written by `spacer plan` (format version 1, see `docs/CLI.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PathFile {
    /// Format version (1).
    pub version: u32,
    /// The image the path was planned on.
    pub image: String,
    /// `[width, height]` of the image in pixels.
    pub image_size: [u32; 2],
    /// `[width, height]` of the costmap in cells.
    pub costmap_size: [u32; 2],
    /// The costmap method.
    pub method: String,
    /// Metres per image pixel.
    pub resolution_m: f64,
    /// Start pixel `[x, y]`.
    pub start_px: [u32; 2],
    /// Goal pixel `[x, y]`.
    pub goal_px: [u32; 2],
    /// Path cost under the costmap (costmap integral plus the per-metre cost).
    pub cost: f64,
    /// Path length in metres.
    pub length_m: f64,
    /// Waypoints `[x, y]` in image pixels (x right, y down), start first.
    pub waypoints_px: Vec<[f32; 2]>,
    /// Waypoints `[x, y]` in metres in the map frame of the exports (origin at the lower-left
    /// corner, x right, y up).
    pub waypoints_m: Vec<[f64; 2]>,
    /// Heading at each waypoint in the map frame, radians counter-clockwise from +x.
    pub headings_rad: Vec<f64>,
}

/// A costmap and a path planned on it, with everything needed to write them out.
#[derive(Debug, Clone)]
pub struct PlanRun {
    /// The costmap.
    pub raster: Costmap,
    /// The path in costmap cells.
    pub path: PlannedPath,
    /// The path file.
    pub file: PathFile,
}

/// What to plan: an image, a context, a start and a goal.
#[derive(Debug, Clone, Copy)]
pub struct PlanRequest<'a> {
    /// Name of the image, written to the path file.
    pub image_name: &'a str,
    /// The terrain image.
    pub image: &'a image::RgbImage,
    /// The preference context.
    pub context: &'a PreferenceContext,
    /// Start pixel `(x, y)`.
    pub start_px: (u32, u32),
    /// Goal pixel `(x, y)`.
    pub goal_px: (u32, u32),
    /// Metres per image pixel.
    pub resolution_m: f64,
}

impl PlanRequest<'_> {
    /// Errors unless the start and the goal lie inside the image and the context is valid
    /// for it: what [`plan_on_image`] checks before it makes a costmap.
    pub fn check(&self) -> Result<()> {
        let (w, h) = self.image.dimensions();
        for (what, (x, y)) in [("start", self.start_px), ("goal", self.goal_px)] {
            if x >= w || y >= h {
                return Err(Error::invalid(
                    format!("--{what}"),
                    format!("({x}, {y}) is outside the {w} x {h} image"),
                ));
            }
        }
        self.context.validate(Some((w, h)))?;
        Ok(())
    }
}

/// Computes the costmap of the request's image under its context and plans from start to goal.
pub fn plan_on_image(
    engine: &Engine,
    req: &PlanRequest<'_>,
    progress: &Progress,
) -> Result<PlanRun> {
    plan_with(engine, req, progress, || {
        let method = &engine.method;
        match method.planning_costmap(req.image, req.context, progress)? {
            Some(c) => Ok(c),
            None => method.costmap(req.image, req.context, progress),
        }
    })
}

/// [`plan_on_image`] from the image's prepared work (the engine's
/// [`crate::CostmapMethod::prepare`] of `req.image`), so that plans under several contexts
/// encode the image once.
pub fn plan_on_prepared_image(
    engine: &Engine,
    req: &PlanRequest<'_>,
    prepared: &PreparedImage,
    progress: &Progress,
) -> Result<PlanRun> {
    plan_with(engine, req, progress, || {
        let method = &engine.method;
        match method.planning_costmap_prepared(req.image, prepared, req.context, progress)? {
            Some(c) => Ok(c),
            None => method.costmap_prepared(req.image, prepared, req.context, progress),
        }
    })
}

/// Checks the request, makes its costmap with `costmap` and plans on it.
fn plan_with(
    engine: &Engine,
    req: &PlanRequest<'_>,
    progress: &Progress,
    costmap: impl FnOnce() -> Result<Costmap>,
) -> Result<PlanRun> {
    let PlanRequest {
        image_name,
        image,
        start_px,
        goal_px,
        resolution_m,
        ..
    } = *req;
    req.check()?;
    let (w, h) = image.dimensions();
    let raster = costmap()?;
    progress.set(0.8, "planning");
    let cell_size_m = resolution_m * f64::from(w) / f64::from(raster.width());
    let path = engine.planner.plan(
        &raster,
        cell_size_m,
        pixel_to_cell(start_px, (w, h), &raster),
        pixel_to_cell(goal_px, (w, h), &raster),
    )?;
    let waypoints_px: Vec<[f32; 2]> = path
        .waypoints_cells
        .iter()
        .map(|&c| {
            let p = cell_to_pixel(c, (w, h), &raster);
            [p.0, p.1]
        })
        .collect();
    let waypoints_m = waypoints_px
        .iter()
        .map(|p| {
            [
                f64::from(p[0]) * resolution_m,
                (f64::from(h) - f64::from(p[1])) * resolution_m,
            ]
        })
        .collect();
    // Image y points down, the map frame's y up: headings flip sign (`0.0 - a`, not `-a`, so
    // that a heading of 0 stays +0.0 rather than -0.0).
    let headings_rad = path
        .headings_rad
        .iter()
        .map(|&a| 0.0 - f64::from(a))
        .collect();
    let file = PathFile {
        version: 1,
        image: image_name.to_owned(),
        image_size: [w, h],
        costmap_size: [raster.width(), raster.height()],
        method: engine.method.name().to_owned(),
        resolution_m,
        start_px: [start_px.0, start_px.1],
        goal_px: [goal_px.0, goal_px.1],
        cost: path.cost,
        length_m: path.length_m,
        waypoints_px,
        waypoints_m,
        headings_rad,
    };
    progress.set(1.0, "done");
    Ok(PlanRun { raster, path, file })
}

/// The overlay picture of a plan run.
pub fn overlay_of(image: &image::RgbImage, run: &PlanRun) -> image::RgbImage {
    let px: Vec<(f32, f32)> = run.file.waypoints_px.iter().map(|p| (p[0], p[1])).collect();
    let s = run.file.start_px;
    let g = run.file.goal_px;
    render_overlay(
        image,
        &run.raster,
        Some(&px),
        Some((
            (s[0] as f32 + 0.5, s[1] as f32 + 0.5),
            (g[0] as f32 + 0.5, g[1] as f32 + 0.5),
        )),
        &OverlayConfig::default(),
    )
}

/// The path JSON's bytes (format version 1, `docs/CLI.md`), pretty-printed with a final newline.
pub fn path_json_bytes(file: &PathFile) -> Result<Vec<u8>> {
    let text = serde_json::to_string_pretty(file).map_err(|source| Error::Json {
        what: "path JSON",
        source,
    })?;
    Ok(format!("{text}\n").into_bytes())
}

/// Writes the path JSON atomically.
pub(crate) fn write_path_json(path: &Path, file: &PathFile) -> Result<()> {
    write_atomic(path, &path_json_bytes(file)?)
}

/// What the demo wrote.
#[derive(Debug, Clone)]
pub struct DemoOutputs {
    /// Colour picture of the costmap.
    pub costmap_png: PathBuf,
    /// The costmap values as a 16-bit PNG.
    pub costmap_png16: PathBuf,
    /// The image with the path over the costmap it was planned on (the planner's costmap,
    /// [`crate::CostmapMethod::planning_costmap`]).
    pub overlay_png: PathBuf,
    /// The path JSON.
    pub path_json: PathBuf,
    /// The costmap method used.
    pub method: String,
    /// Path length in metres.
    pub length_m: f64,
}

/// Runs the demo: the example of `manifest_path` through `engine`, outputs into `out_dir`.
pub fn run_demo(engine: &Engine, manifest_path: &Path, out_dir: &Path) -> Result<DemoOutputs> {
    let manifest = load_manifest(manifest_path)?;
    let base = manifest_path.parent().unwrap_or(Path::new("."));
    let image_path = base.join(&manifest.image);
    let image = load_image(&image_path)?;
    let context = load_context(&base.join(&manifest.prefs), Some(image.dimensions()))?;
    let image_name = image_path.display().to_string();
    let req = PlanRequest {
        image_name: &image_name,
        image: &image,
        context: &context,
        start_px: (manifest.start[0], manifest.start[1]),
        goal_px: (manifest.goal[0], manifest.goal[1]),
        resolution_m: manifest.resolution_m,
    };
    let progress = Progress::new();
    // The image is encoded once for the costmap and the planner's costmap.
    let prepared = engine.method.prepare(&image, &progress)?;
    let costmap = engine
        .method
        .costmap_prepared(&image, &prepared, &context, &progress)?;
    let run = plan_on_prepared_image(engine, &req, &prepared, &progress)?;
    let outputs = DemoOutputs {
        costmap_png: out_dir.join("costmap.png"),
        costmap_png16: out_dir.join("costmap-16bit.png"),
        overlay_png: out_dir.join("overlay.png"),
        path_json: out_dir.join("path.json"),
        method: run.file.method.clone(),
        length_m: run.file.length_m,
    };
    write_atomic(&outputs.costmap_png, &png_bytes_rgba(&colorize(&costmap))?)?;
    write_atomic(&outputs.costmap_png16, &crate::png16_bytes(&costmap)?)?;
    write_atomic(
        &outputs.overlay_png,
        &png_bytes_rgb(&overlay_of(&image, &run))?,
    )?;
    write_path_json(&outputs.path_json, &run.file)?;
    Ok(outputs)
}

/// `data/examples/demo/example.json` of the workspace this crate was built in.
pub fn default_example_manifest() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/examples/demo/example.json")
}
