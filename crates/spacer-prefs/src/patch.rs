//! Terrain patches: a pixel rectangle in the operator's image, or an image file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// One side of a scaled preference: an example of a terrain.
///
/// In JSON a patch is an object tagged by `"kind"`:
/// `{"kind": "rect", "x": 10, "y": 20, "width": 32, "height": 32}` or
/// `{"kind": "file", "path": "patches/grass.png"}`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Patch {
    /// A rectangle of pixels in the operator's image; `(x, y)` is the top-left corner,
    /// x to the right, y down, in pixels.
    Rect {
        /// Column of the left edge, in pixels.
        x: u32,
        /// Row of the top edge, in pixels.
        y: u32,
        /// Width in pixels (at least 1).
        width: u32,
        /// Height in pixels (at least 1).
        height: u32,
    },
    /// An image file showing the terrain. A relative path is relative to the directory of the
    /// context file it came from (see [`Patch::resolved_path`]).
    File {
        /// Path of the image file.
        path: PathBuf,
    },
}

impl Patch {
    /// A rectangle patch.
    pub fn rect(x: u32, y: u32, width: u32, height: u32) -> Self {
        Self::Rect {
            x,
            y,
            width,
            height,
        }
    }

    /// A file patch.
    pub fn file(path: impl Into<PathBuf>) -> Self {
        Self::File { path: path.into() }
    }

    /// For a file patch, its path resolved against `base_dir` (the directory of the context
    /// file) when relative; `None` for a rectangle.
    pub fn resolved_path(&self, base_dir: &Path) -> Option<PathBuf> {
        match self {
            Self::Rect { .. } => None,
            Self::File { path } if path.is_absolute() => Some(path.clone()),
            Self::File { path } => Some(base_dir.join(path)),
        }
    }

    /// Checks that the patch is non-empty and, for a rectangle when `image_size`
    /// (`(width, height)` in pixels) is known, that it lies inside the image.
    /// On failure returns the reason as a sentence fragment.
    pub(crate) fn check(&self, image_size: Option<(u32, u32)>) -> Result<(), String> {
        match self {
            Self::Rect {
                x,
                y,
                width,
                height,
            } => {
                if *width == 0 || *height == 0 {
                    return Err(format!(
                        "rectangle at ({x}, {y}) is empty ({width} x {height} pixels); give a width and height of at least 1"
                    ));
                }
                let right = u64::from(*x) + u64::from(*width);
                let bottom = u64::from(*y) + u64::from(*height);
                if let Some((image_w, image_h)) = image_size {
                    if right > u64::from(image_w) || bottom > u64::from(image_h) {
                        return Err(format!(
                            "rectangle x {x}..{right}, y {y}..{bottom} lies outside the {image_w} x {image_h} image"
                        ));
                    }
                } else if right > u64::from(u32::MAX) || bottom > u64::from(u32::MAX) {
                    return Err(format!(
                        "rectangle x {x}..{right}, y {y}..{bottom} extends past the largest possible image"
                    ));
                }
                Ok(())
            }
            Self::File { path } => {
                if path.as_os_str().is_empty() {
                    Err("file patch has an empty path; name an image file".to_owned())
                } else {
                    Ok(())
                }
            }
        }
    }
}
