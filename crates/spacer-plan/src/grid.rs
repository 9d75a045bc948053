//! The costmap grid the planner searches: f32 costs per cell, a cell size in metres and an
//! impassable mask, with loading and atomic saving as float32 `.npy`, 16-bit PNG and a JSON
//! header that names either.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::npy;
use crate::{Error, Result};

/// A costmap: `width x height` cells, row-major (`index = y * width + x`, x the column, y the
/// row), each with a cost per metre travelled inside it (>= 0) or marked impassable.
///
/// Impassable cells store `f32::INFINITY` in [`CostGrid::costs`]; `+inf` in the input is how
/// the constructors and the `.npy` format mark them. NaN and negative costs are rejected.
#[derive(Debug, Clone, PartialEq)]
pub struct CostGrid {
    width: usize,
    height: usize,
    cell_size_m: f64,
    costs: Vec<f32>,
    impassable: Vec<bool>,
}

/// How a JSON header stores the cost values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GridEncoding {
    /// Float32 `.npy`, `+inf` marks impassable cells (lossless).
    NpyF32,
    /// Single-channel 16-bit PNG: `cost = value * png_cost_scale`, and `png_impassable_value`
    /// (65535 when written by this crate) marks impassable cells.
    Png16,
}

/// The JSON header of a costmap (`*.json`): the cell size and where the values are.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridHeader {
    /// Format version, currently 1.
    pub version: u32,
    /// Width in cells (checked against the data).
    pub width: usize,
    /// Height in cells (checked against the data).
    pub height: usize,
    /// Side of one square cell in metres.
    pub cell_size_m: f64,
    /// The data file, relative to the header's directory.
    pub data: PathBuf,
    /// How the data file stores costs.
    pub encoding: GridEncoding,
    /// PNG only: cost of one PNG unit.
    #[serde(default = "default_png_scale")]
    pub png_cost_scale: f64,
    /// PNG only: the value that marks impassable cells, if any.
    #[serde(default)]
    pub png_impassable_value: Option<u16>,
}

fn default_png_scale() -> f64 {
    1.0 / 65535.0
}

/// The largest PNG value that holds a cost when 65535 marks impassable cells.
const PNG_MAX_COST_VALUE: f64 = 65534.0;

impl CostGrid {
    /// A grid from row-major costs; `+inf` marks a cell impassable. Errors on an empty grid,
    /// a length mismatch, NaN or negative costs, or a cell size that is not positive and finite.
    pub fn new(width: usize, height: usize, costs: Vec<f32>, cell_size_m: f64) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::EmptyGrid { width, height });
        }
        let expected = width
            .checked_mul(height)
            .ok_or(Error::EmptyGrid { width, height })?;
        if costs.len() != expected {
            return Err(Error::SizeMismatch {
                width,
                height,
                expected,
                len: costs.len(),
            });
        }
        if !(cell_size_m.is_finite() && cell_size_m > 0.0) {
            return Err(Error::InvalidCellSize { cell_size_m });
        }
        let mut impassable = vec![false; expected];
        for (i, &c) in costs.iter().enumerate() {
            if c.is_nan() {
                return Err(Error::NanCost {
                    x: i % width,
                    y: i / width,
                });
            }
            if c < 0.0 {
                return Err(Error::NegativeCost {
                    x: i % width,
                    y: i / width,
                    value: c,
                });
            }
            impassable[i] = c == f32::INFINITY;
        }
        Ok(Self {
            width,
            height,
            cell_size_m,
            costs,
            impassable,
        })
    }

    /// A grid where every cell has the same cost.
    pub fn uniform(width: usize, height: usize, cost: f32, cell_size_m: f64) -> Result<Self> {
        Self::new(
            width,
            height,
            vec![cost; width.saturating_mul(height)],
            cell_size_m,
        )
    }

    /// Marks the cells where `mask` is true impassable (in addition to any already marked).
    pub fn with_impassable(mut self, mask: &[bool]) -> Result<Self> {
        if mask.len() != self.costs.len() {
            return Err(Error::SizeMismatch {
                width: self.width,
                height: self.height,
                expected: self.costs.len(),
                len: mask.len(),
            });
        }
        for (i, &blocked) in mask.iter().enumerate() {
            if blocked {
                self.impassable[i] = true;
                self.costs[i] = f32::INFINITY;
            }
        }
        Ok(self)
    }

    /// The same costs with another cell size.
    pub fn with_cell_size_m(mut self, cell_size_m: f64) -> Result<Self> {
        if !(cell_size_m.is_finite() && cell_size_m > 0.0) {
            return Err(Error::InvalidCellSize { cell_size_m });
        }
        self.cell_size_m = cell_size_m;
        Ok(self)
    }

    /// Width in cells.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in cells.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Side of one square cell in metres.
    pub fn cell_size_m(&self) -> f64 {
        self.cell_size_m
    }

    /// Row-major costs; impassable cells hold `f32::INFINITY`.
    pub fn costs(&self) -> &[f32] {
        &self.costs
    }

    /// Row-major impassable mask.
    pub fn impassable(&self) -> &[bool] {
        &self.impassable
    }

    /// The cost of cell `(x, y)` (`+inf` when impassable), or `None` outside the grid.
    pub fn cost(&self, x: usize, y: usize) -> Option<f32> {
        (x < self.width && y < self.height).then(|| self.costs[y * self.width + x])
    }

    /// Whether `(x, y)` is inside the grid and impassable.
    pub fn is_impassable(&self, x: usize, y: usize) -> bool {
        x < self.width && y < self.height && self.impassable[y * self.width + x]
    }

    /// Whether `(x, y)` is inside the grid.
    pub fn contains(&self, x: usize, y: usize) -> bool {
        x < self.width && y < self.height
    }

    /// The smallest cost of a passable cell, `None` when every cell is impassable.
    pub fn min_passable_cost(&self) -> Option<f32> {
        self.costs
            .iter()
            .filter(|c| c.is_finite())
            .copied()
            .reduce(f32::min)
    }

    /// The largest cost of a passable cell, `None` when every cell is impassable.
    pub fn max_passable_cost(&self) -> Option<f32> {
        self.costs
            .iter()
            .filter(|c| c.is_finite())
            .copied()
            .reduce(f32::max)
    }

    /// Loads a costmap by extension: `.json` (header naming an `.npy` or PNG), `.npy`
    /// (float32/float64, `+inf` = impassable, cell size 1 m) or `.png` (16-bit grey:
    /// `cost = value / 65535`; 8-bit grey: `value / 255`; cell size 1 m, no impassable cells).
    pub fn load(path: &Path) -> Result<Self> {
        match extension(path).as_str() {
            "json" => Self::load_json(path),
            "npy" => Self::load_npy(path),
            "png" => Self::load_png(path, 1.0 / 65535.0, None, 1.0),
            other => Err(Error::Format {
                path: path.to_path_buf(),
                reason: format!(
                    "unknown extension {other:?}; use .json (header), .npy (float32) or .png (16-bit grey)"
                ),
            }),
        }
    }

    /// Loads a float32 `.npy` file (cell size 1 m).
    pub fn load_npy(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let (height, width, values) = npy::read_npy_2d(&bytes).map_err(|reason| Error::Format {
            path: path.to_path_buf(),
            reason,
        })?;
        Self::new(width, height, values, 1.0)
    }

    fn load_png(
        path: &Path,
        scale: f64,
        impassable_value: Option<u16>,
        cell_size_m: f64,
    ) -> Result<Self> {
        let img = image::open(path).map_err(|source| Error::Image {
            path: path.to_path_buf(),
            source,
        })?;
        let (width, height) = (img.width() as usize, img.height() as usize);
        let values: Vec<f32> = match img {
            image::DynamicImage::ImageLuma16(buf) => buf
                .into_raw()
                .into_iter()
                .map(|v| {
                    if Some(v) == impassable_value {
                        f32::INFINITY
                    } else {
                        (f64::from(v) * scale) as f32
                    }
                })
                .collect(),
            image::DynamicImage::ImageLuma8(buf) if impassable_value.is_none() => buf
                .into_raw()
                .into_iter()
                .map(|v| (f64::from(v) / 255.0) as f32)
                .collect(),
            other => {
                return Err(Error::Format {
                    path: path.to_path_buf(),
                    reason: format!(
                        "colour type {:?}; a costmap PNG must be single-channel 16-bit grey",
                        other.color()
                    ),
                })
            }
        };
        Self::new(width, height, values, cell_size_m)
    }

    /// Loads a JSON header and the data file it names.
    pub fn load_json(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let header: GridHeader = serde_json::from_str(&text).map_err(|e| Error::Format {
            path: path.to_path_buf(),
            reason: format!("bad JSON header: {e}"),
        })?;
        if header.version != 1 {
            return Err(Error::Format {
                path: path.to_path_buf(),
                reason: format!(
                    "header version {} is not supported (expected 1)",
                    header.version
                ),
            });
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        let data_path = dir.join(&header.data);
        let grid = match header.encoding {
            GridEncoding::NpyF32 => {
                Self::load_npy(&data_path)?.with_cell_size_m(header.cell_size_m)?
            }
            GridEncoding::Png16 => {
                if !(header.png_cost_scale.is_finite() && header.png_cost_scale >= 0.0) {
                    return Err(Error::Format {
                        path: path.to_path_buf(),
                        reason: "png_cost_scale must be a finite number >= 0".into(),
                    });
                }
                Self::load_png(
                    &data_path,
                    header.png_cost_scale,
                    header.png_impassable_value,
                    header.cell_size_m,
                )?
            }
        };
        if (grid.width, grid.height) != (header.width, header.height) {
            return Err(Error::Format {
                path: path.to_path_buf(),
                reason: format!(
                    "header says {}x{} but {} holds {}x{}",
                    header.width,
                    header.height,
                    data_path.display(),
                    grid.width,
                    grid.height
                ),
            });
        }
        Ok(grid)
    }

    /// The float32 `.npy` file [`CostGrid::save_npy`] writes, in memory.
    pub fn npy_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        // Writing into a Vec fails only for a header above 65535 bytes, which two numbers
        // cannot make.
        if npy::write_npy_f32(&mut out, self.height, self.width, &self.costs).is_err() {
            out.clear();
        }
        out
    }

    /// Saves as float32 `.npy` (`+inf` for impassable cells), atomically.
    pub fn save_npy(&self, path: &Path) -> Result<()> {
        write_atomic(path, |f| {
            npy::write_npy_f32(f, self.height, self.width, &self.costs)
        })
    }

    /// Saves as a bare 16-bit grey PNG with `value = round(cost * 65535)`, atomically. Needs
    /// every cost in `[0, 1]` and no impassable cell; otherwise use [`CostGrid::save_json`].
    pub fn save_png16(&self, path: &Path) -> Result<()> {
        if let Some((i, &c)) = self
            .costs
            .iter()
            .enumerate()
            .find(|(_, c)| !(0.0..=1.0).contains(*c))
        {
            return Err(Error::Format {
                path: path.to_path_buf(),
                reason: format!(
                    "cell ({}, {}) has cost {c}: a bare PNG holds costs in [0, 1] only; save with a JSON header instead",
                    i % self.width,
                    i / self.width
                ),
            });
        }
        let values: Vec<u16> = self
            .costs
            .iter()
            .map(|&c| (f64::from(c) * 65535.0).round() as u16)
            .collect();
        self.write_png16(path, values)
    }

    fn write_png16(&self, path: &Path, values: Vec<u16>) -> Result<()> {
        let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
            self.width as u32,
            self.height as u32,
            values,
        )
        .ok_or_else(|| Error::Format {
            path: path.to_path_buf(),
            reason: "grid too large for a PNG".into(),
        })?;
        let mut encoded = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut encoded),
            image::ImageFormat::Png,
        )
        .map_err(|source| Error::Image {
            path: path.to_path_buf(),
            source,
        })?;
        write_atomic(path, |f| f.write_all(&encoded))
    }

    /// Saves a JSON header at `path` and the data beside it (same stem, `.npy` or `.png`),
    /// both atomically. PNG stores `value = round(cost / max_cost * 65534)` and 65535 for
    /// impassable cells, so it is lossy (16 bits); `.npy` is exact.
    pub fn save_json(&self, path: &Path, encoding: GridEncoding) -> Result<()> {
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "costmap".into());
        let dir = path.parent().unwrap_or(Path::new(""));
        let (data_name, png_cost_scale, png_impassable_value) = match encoding {
            GridEncoding::NpyF32 => {
                let name = format!("{stem}.npy");
                self.save_npy(&dir.join(&name))?;
                (name, default_png_scale(), None)
            }
            GridEncoding::Png16 => {
                let max = f64::from(self.max_passable_cost().unwrap_or(0.0));
                let scale = if max > 0.0 {
                    max / PNG_MAX_COST_VALUE
                } else {
                    1.0 / PNG_MAX_COST_VALUE
                };
                let values = self
                    .costs
                    .iter()
                    .map(|&c| {
                        if c.is_finite() {
                            (f64::from(c) / scale).round().min(PNG_MAX_COST_VALUE) as u16
                        } else {
                            u16::MAX
                        }
                    })
                    .collect();
                let name = format!("{stem}.png");
                self.write_png16(&dir.join(&name), values)?;
                (name, scale, Some(u16::MAX))
            }
        };
        let header = GridHeader {
            version: 1,
            width: self.width,
            height: self.height,
            cell_size_m: self.cell_size_m,
            data: PathBuf::from(data_name),
            encoding,
            png_cost_scale,
            png_impassable_value,
        };
        let text = serde_json::to_string_pretty(&header).map_err(|e| Error::Format {
            path: path.to_path_buf(),
            reason: format!("cannot serialise header: {e}"),
        })?;
        write_atomic(path, |f| f.write_all(text.as_bytes()))
    }
}

fn extension(path: &Path) -> String {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
}

/// Writes a file atomically with `write` ([`spacer_io::write_atomic_with`]).
pub(crate) fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> Result<()> {
    Ok(spacer_io::write_atomic_with(path, write)?)
}
