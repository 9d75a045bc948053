//! The work behind every command: a costmap method (SPACER or the training-free nearest-patch
//! costmap) and a planner, with the image size limits shared by the CLI and the server.

use std::any::Any;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use image::RgbImage;
use spacer_prefs::{BradleyTerry, PreferenceContext};

use crate::{Error, Result};
use spacer_model::Costmap;

/// Largest image side accepted, in pixels.
pub(crate) const MAX_IMAGE_SIDE: u32 = 4096;
/// Largest image accepted, in pixels (width * height).
pub(crate) const MAX_IMAGE_PIXELS: u64 = 16 * 1024 * 1024;

/// Progress of a long piece of work: a fraction in [0, 1] and the stage's name, shared between
/// the worker that sets it and whoever shows it.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    inner: Arc<Mutex<(f32, String)>>,
}

impl Progress {
    /// A fresh progress at 0 with no stage.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets the fraction done (clamped to [0, 1]) and the stage.
    pub fn set(&self, fraction: f32, stage: &str) {
        if let Ok(mut guard) = self.inner.lock() {
            guard.0 = if fraction.is_finite() {
                fraction.clamp(0.0, 1.0)
            } else {
                0.0
            };
            guard.1.clear();
            guard.1.push_str(stage);
        }
    }

    /// The fraction done and the stage.
    pub fn get(&self) -> (f32, String) {
        self.inner
            .lock()
            .map(|g| (g.0, g.1.clone()))
            .unwrap_or((0.0, String::new()))
    }
}

/// A way of turning an image and a preference context into a costmap.
///
/// A method whose work splits into a part that depends on the image alone (the frozen
/// encoder's latents) and a part that depends on the context implements
/// [`CostmapMethod::prepare`] and [`CostmapMethod::costmap_prepared`], so that the costmaps
/// of one image under changing contexts run only the second part. The defaults keep nothing
/// and make every costmap from scratch.
pub trait CostmapMethod: Send + Sync {
    /// Short name (`spacer`, `nearest-patch`).
    fn name(&self) -> &'static str;
    /// The Bradley-Terry model whose scale the costmaps are on: the figures shown with a
    /// costmap (the strength each pair achieves) must use it.
    fn bradley_terry(&self) -> BradleyTerry;
    /// The costmap of `image` under `context`, reporting progress.
    fn costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Costmap>;
    /// The work on `image` that no context changes, kept for
    /// [`CostmapMethod::costmap_prepared`]. The default keeps nothing.
    fn prepare(&self, image: &RgbImage, progress: &Progress) -> Result<PreparedImage> {
        let _ = progress;
        Ok(PreparedImage::nothing(self.name(), image.dimensions()))
    }
    /// The costmap of `image` under `context` from the image's [`CostmapMethod::prepare`]:
    /// bit for bit [`CostmapMethod::costmap`]. The default makes it from scratch.
    fn costmap_prepared(
        &self,
        image: &RgbImage,
        prepared: &PreparedImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Costmap> {
        let _ = prepared;
        self.costmap(image, context, progress)
    }
    /// The costmap of `image` under `context` as a planner is given it, where that differs
    /// from [`CostmapMethod::costmap`]; `None` (the default): plan on that one. SPACER gives a
    /// planner each pixel's expected cost over the terrains it may be
    /// ([`spacer_model::AnchorNet::for_planning`]).
    fn planning_costmap(
        &self,
        image: &RgbImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Option<Costmap>> {
        let _ = (image, context, progress);
        Ok(None)
    }
    /// [`CostmapMethod::planning_costmap`] from the image's [`CostmapMethod::prepare`].
    fn planning_costmap_prepared(
        &self,
        image: &RgbImage,
        prepared: &PreparedImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<Option<Costmap>> {
        let _ = (image, prepared, context, progress);
        Ok(None)
    }
    /// [`CostmapMethod::costmap_prepared`] and [`CostmapMethod::planning_costmap_prepared`]
    /// together, each bit for bit as made alone; a method may share their work (SPACER's
    /// differ only in the sharpness applied to the same logits).
    fn costmaps_prepared(
        &self,
        image: &RgbImage,
        prepared: &PreparedImage,
        context: &PreferenceContext,
        progress: &Progress,
    ) -> Result<(Costmap, Option<Costmap>)> {
        let costmap = self.costmap_prepared(image, prepared, context, progress)?;
        let planning = self.planning_costmap_prepared(image, prepared, context, progress)?;
        Ok((costmap, planning))
    }
}

/// What a [`CostmapMethod`] keeps of an image between costmaps ([`CostmapMethod::prepare`]):
/// the method's own type behind a shared pointer, with the image's size and the bytes it holds,
/// so that a store of images can count it in its budget. Cloning shares it.
#[derive(Clone)]
pub struct PreparedImage {
    method: &'static str,
    dimensions: (u32, u32),
    bytes: usize,
    work: Option<Arc<dyn Any + Send + Sync>>,
}

impl std::fmt::Debug for PreparedImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PreparedImage")
            .field("method", &self.method)
            .field("dimensions", &self.dimensions)
            .field("bytes", &self.bytes)
            .field("keeps_work", &self.work.is_some())
            .finish()
    }
}

impl PreparedImage {
    /// The work `work` of method `method` on an image of `dimensions` `(width, height)`,
    /// holding `bytes` bytes.
    pub fn new<T: Any + Send + Sync>(
        method: &'static str,
        dimensions: (u32, u32),
        bytes: usize,
        work: T,
    ) -> Self {
        Self {
            method,
            dimensions,
            bytes,
            work: Some(Arc::new(work)),
        }
    }

    /// Nothing kept: for a method that makes every costmap from scratch.
    pub fn nothing(method: &'static str, dimensions: (u32, u32)) -> Self {
        Self {
            method,
            dimensions,
            bytes: 0,
            work: None,
        }
    }

    /// The method that made it.
    pub fn method(&self) -> &'static str {
        self.method
    }

    /// The `(width, height)` of the image it was made from.
    pub fn dimensions(&self) -> (u32, u32) {
        self.dimensions
    }

    /// The bytes it holds.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// The work as method `method` made it for `image`: an error when another method made
    /// it, when it was made from an image of another size, or when it holds something else.
    pub fn work<T: Any>(&self, method: &'static str, image: &RgbImage) -> Result<&T> {
        let wrong = |why: String| Error::Costmap {
            method,
            message: format!("{why}; prepare the image again with this method"),
        };
        if self.method != method {
            return Err(wrong(format!(
                "the image was prepared by the method {}",
                self.method
            )));
        }
        if self.dimensions != image.dimensions() {
            return Err(wrong(format!(
                "the image was prepared at {}x{} pixels but is {}x{}",
                self.dimensions.0,
                self.dimensions.1,
                image.width(),
                image.height()
            )));
        }
        self.work
            .as_deref()
            .and_then(|w| w.downcast_ref::<T>())
            .ok_or_else(|| wrong("the prepared work is not this method's".into()))
    }
}

/// A planned path, in the costmap's cell coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedPath {
    /// Waypoints `(x, y)` in cells (cell centres are at `i + 0.5`), start first.
    pub waypoints_cells: Vec<(f32, f32)>,
    /// Heading at each waypoint, in radians (x right, y down, counter-clockwise on screen is
    /// negative), as the planner reports it.
    pub headings_rad: Vec<f32>,
    /// Total cost of the path under the costmap it was planned on.
    pub cost: f64,
    /// Length of the path in metres.
    pub length_m: f64,
}

/// A planner over costmaps.
pub trait PathPlanner: Send + Sync {
    /// Short name.
    fn name(&self) -> &'static str;
    /// A path from `start` to `goal` (cells `(x, y)`) over `raster`, whose cells are
    /// `cell_size_m` metres wide.
    fn plan(
        &self,
        raster: &Costmap,
        cell_size_m: f64,
        start: (u32, u32),
        goal: (u32, u32),
    ) -> Result<PlannedPath>;
}

/// A costmap method and a planner together, as every command uses them.
#[derive(Clone)]
pub struct Engine {
    /// The costmap method.
    pub method: Arc<dyn CostmapMethod>,
    /// The planner.
    pub planner: Arc<dyn PathPlanner>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("method", &self.method.name())
            .field("planner", &self.planner.name())
            .finish()
    }
}

/// Checks image dimensions against [`MAX_IMAGE_SIDE`] and [`MAX_IMAGE_PIXELS`].
pub(crate) fn check_dimensions(width: u32, height: u32) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::invalid(
            "image",
            format!("is {width} x {height} pixels; it has no pixels"),
        ));
    }
    if width > MAX_IMAGE_SIDE
        || height > MAX_IMAGE_SIDE
        || u64::from(width) * u64::from(height) > MAX_IMAGE_PIXELS
    {
        return Err(Error::ImageTooLarge {
            width,
            height,
            max_side: MAX_IMAGE_SIDE,
            max_pixels: MAX_IMAGE_PIXELS,
        });
    }
    Ok(())
}

/// Image pixel `(x, y)` to the costmap cell that covers it.
pub(crate) fn pixel_to_cell(
    px: (u32, u32),
    image_size: (u32, u32),
    raster: &Costmap,
) -> (u32, u32) {
    let scale = |p: u32, img: u32, cells: u32| {
        ((u64::from(p) * u64::from(cells) / u64::from(img.max(1))) as u32)
            .min(cells.saturating_sub(1))
    };
    (
        scale(px.0, image_size.0, raster.width()),
        scale(px.1, image_size.1, raster.height()),
    )
}

/// Costmap cell coordinates `(x, y)` (fractional) to image pixel coordinates.
pub(crate) fn cell_to_pixel(
    cell: (f32, f32),
    image_size: (u32, u32),
    raster: &Costmap,
) -> (f32, f32) {
    (
        cell.0 * image_size.0 as f32 / raster.width() as f32,
        cell.1 * image_size.1 as f32 / raster.height() as f32,
    )
}

/// Where the default SPACER checkpoint is looked for: `SPACER_CHECKPOINT`, then
/// `data/checkpoints/spacer-default` under the current directory, then under the workspace this
/// binary was built from.
pub(crate) fn default_checkpoint_candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(dir) = std::env::var_os("SPACER_CHECKPOINT") {
        out.push(PathBuf::from(dir));
    }
    out.push(PathBuf::from("data/checkpoints/spacer-default"));
    out.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/checkpoints/spacer-default"));
    out
}

/// Where the context-anchored checkpoint is looked for, in order: `SPACER_ANCHOR`, then
/// `data/checkpoints/spacer-anchored` under the current folder and under this workspace.
pub(crate) fn default_anchor_candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(dir) = std::env::var_os("SPACER_ANCHOR") {
        out.push(PathBuf::from(dir));
    }
    out.push(PathBuf::from("data/checkpoints/spacer-anchored"));
    out.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/checkpoints/spacer-anchored"));
    out
}

/// The first anchored checkpoint directory among the candidates that exists.
pub(crate) fn find_default_anchor() -> Option<PathBuf> {
    default_anchor_candidates().into_iter().find(|p| p.is_dir())
}

/// The first checkpoint directory among the candidates that exists.
pub(crate) fn find_default_checkpoint() -> Option<PathBuf> {
    default_checkpoint_candidates()
        .into_iter()
        .find(|p| p.is_dir())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dimension_limits() {
        assert!(check_dimensions(4096, 4096).is_ok());
        assert!(check_dimensions(4097, 10).is_err());
        assert!(check_dimensions(0, 10).is_err());
    }

    #[test]
    fn pixel_cell_mapping_round_trips_at_equal_size() {
        let r = Costmap::new(100, 50, vec![0.0; 5000]).expect("raster");
        assert_eq!(pixel_to_cell((99, 49), (100, 50), &r), (99, 49));
        assert_eq!(pixel_to_cell((199, 99), (200, 100), &r), (99, 49));
        assert_eq!(cell_to_pixel((50.0, 25.0), (200, 100), &r), (100.0, 50.0));
    }
}
