//! Costmap exports for robot stacks: 16-bit PNG, float32 `.npy`, ROS `map_server` PGM + YAML,
//! and Nav2 `costmap_2d` cost values. The value mappings are documented in `docs/CLI.md`.

use std::path::{Path, PathBuf};

use crate::{Error, Result};
use spacer_model::Costmap;

/// Largest Nav2 cost a graded (non-obstacle) cell gets.
pub(crate) const NAV2_MAX_GRADED: u8 = 252;
/// Nav2 cost of a cell inside the robot's inscribed radius of an obstacle.
pub const NAV2_INSCRIBED: u8 = 253;
/// Nav2 cost of an obstacle.
pub const NAV2_LETHAL: u8 = 254;
/// Nav2 cost of a cell with no information.
pub const NAV2_UNKNOWN: u8 = 255;

/// The file formats a costmap can be written in, chosen by the output's extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ExportFormat {
    /// `.png`: 16-bit grayscale PNG (cost 0 -> 0, cost 1 -> 65535), or 8-bit with `--nav2`.
    Png,
    /// `.npy`: NumPy array, `float32` (height, width), or `uint8` with `--nav2`.
    Npy,
    /// `.pgm`: ROS `map_server` map (binary P5) plus a `.yaml` beside it.
    Pgm,
}

impl ExportFormat {
    /// The format for `path`'s extension.
    pub(crate) fn from_path(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("png") => Ok(Self::Png),
            Some("npy") => Ok(Self::Npy),
            Some("pgm") => Ok(Self::Pgm),
            _ => Err(Error::invalid(
                "--out",
                format!(
                    "{} has no known extension; use .png (16-bit), .npy (float32) or .pgm (ROS map_server, with a .yaml)",
                    path.display()
                ),
            )),
        }
    }
}

/// How costs become robot-stack values.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportConfig {
    /// Metres per cell, written to the map_server YAML.
    pub resolution_m: f64,
    /// Pose of the lower-left cell in the map frame, `[x_m, y_m, yaw_rad]`.
    pub origin: [f64; 3],
    /// Write Nav2 `costmap_2d` cost values (u8 0..=255) instead of costs or occupancy.
    pub nav2: bool,
    /// Costs at or above this are obstacles (Nav2 254, occupancy 100); `None`: no obstacles.
    pub lethal_cost: Option<f32>,
    /// With `nav2`, cells closer than this to an obstacle get the inscribed cost 253.
    pub inscribed_radius_m: f64,
}

impl Default for ExportConfig {
    fn default() -> Self {
        Self {
            resolution_m: 0.1,
            origin: [0.0, 0.0, 0.0],
            nav2: false,
            lethal_cost: None,
            inscribed_radius_m: 0.0,
        }
    }
}

impl ExportConfig {
    /// Checks the settings (resolution, origin, radius, lethal cost), before any work.
    pub fn check(&self) -> Result<()> {
        if !(self.resolution_m.is_finite() && self.resolution_m > 0.0) {
            return Err(Error::invalid(
                "--resolution",
                format!(
                    "{} is not a positive number of metres per cell",
                    self.resolution_m
                ),
            ));
        }
        if self.origin.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                "--origin",
                "must be three finite numbers x,y,yaw",
            ));
        }
        if !(self.inscribed_radius_m.is_finite() && self.inscribed_radius_m >= 0.0) {
            return Err(Error::invalid(
                "--inscribed-radius",
                format!(
                    "{} is not a radius in metres (0 or more)",
                    self.inscribed_radius_m
                ),
            ));
        }
        if let Some(lethal) = self.lethal_cost {
            if !lethal.is_finite() {
                return Err(Error::invalid("--lethal-above", "must be a finite cost"));
            }
        }
        Ok(())
    }

    fn is_lethal(&self, cost: f32) -> bool {
        self.lethal_cost.is_some_and(|l| cost >= l)
    }
}

/// Nav2 `costmap_2d` values for each cell: unknown (non-finite) 255, lethal 254, within the
/// inscribed radius of a lethal cell 253, otherwise `round(clamp(cost, 0, 1) * 252)`.
pub fn nav2_costs(raster: &Costmap, cfg: &ExportConfig) -> Result<Vec<u8>> {
    cfg.check()?;
    let (w, h) = (raster.width() as usize, raster.height() as usize);
    let mut out: Vec<u8> = raster
        .costs()
        .iter()
        .map(|&c| {
            if !c.is_finite() {
                NAV2_UNKNOWN
            } else if cfg.is_lethal(c) {
                NAV2_LETHAL
            } else {
                (c.clamp(0.0, 1.0) * f32::from(NAV2_MAX_GRADED)).round() as u8
            }
        })
        .collect();
    let radius_cells = cfg.inscribed_radius_m / cfg.resolution_m;
    if radius_cells >= 1.0 {
        let r = radius_cells.floor() as isize;
        let r2 = radius_cells * radius_cells;
        let lethal: Vec<usize> = (0..w * h).filter(|&i| out[i] == NAV2_LETHAL).collect();
        for i in lethal {
            let (cx, cy) = ((i % w) as isize, (i / w) as isize);
            for dy in -r..=r {
                for dx in -r..=r {
                    if ((dx * dx + dy * dy) as f64) > r2 {
                        continue;
                    }
                    let (x, y) = (cx + dx, cy + dy);
                    if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
                        continue;
                    }
                    let j = y as usize * w + x as usize;
                    if out[j] != NAV2_LETHAL && out[j] != NAV2_UNKNOWN {
                        out[j] = NAV2_INSCRIBED;
                    }
                }
            }
        }
    }
    Ok(out)
}

/// ROS `map_server` occupancy in percent for each cell (`None` = unknown): lethal 100,
/// otherwise `round(clamp(cost, 0, 1) * 100)`.
pub(crate) fn occupancy_percent(raster: &Costmap, cfg: &ExportConfig) -> Vec<Option<u8>> {
    raster
        .costs()
        .iter()
        .map(|&c| {
            if !c.is_finite() {
                None
            } else if cfg.is_lethal(c) {
                Some(100)
            } else {
                Some((c.clamp(0.0, 1.0) * 100.0).round() as u8)
            }
        })
        .collect()
}

/// Writes `bytes` to `path` atomically ([`spacer_io::write_atomic`]), creating its folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io("create directory", dir, e))?;
    }
    Ok(spacer_io::write_atomic(path, bytes)?)
}

/// Encodes a PNG from raw grayscale samples (8 or 16 bits).
fn encode_gray_png(
    width: u32,
    height: u32,
    samples_u8: Option<&[u8]>,
    samples_u16: Option<&[u16]>,
) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut buf = Vec::new();
    let encoder = image::codecs::png::PngEncoder::new(&mut buf);
    let result = match (samples_u8, samples_u16) {
        (Some(s), _) => encoder.write_image(s, width, height, image::ExtendedColorType::L8),
        (None, Some(s)) => {
            // `write_image` takes 16-bit samples in native byte order.
            let native: Vec<u8> = s.iter().flat_map(|v| v.to_ne_bytes()).collect();
            encoder.write_image(&native, width, height, image::ExtendedColorType::L16)
        }
        (None, None) => return Err(Error::invalid("png", "no samples")),
    };
    result.map_err(|source| Error::Image {
        what: "encoding PNG".to_owned(),
        source,
    })?;
    Ok(buf)
}

/// A 16-bit grayscale PNG of the costs: `round(clamp(cost, 0, 1) * 65535)`; unknown cells 65535.
pub fn png16_bytes(raster: &Costmap) -> Result<Vec<u8>> {
    let samples: Vec<u16> = raster
        .costs()
        .iter()
        .map(|&c| {
            if c.is_finite() {
                (c.clamp(0.0, 1.0) * 65535.0).round() as u16
            } else {
                u16::MAX
            }
        })
        .collect();
    encode_gray_png(raster.width(), raster.height(), None, Some(&samples))
}

/// NumPy `.npy` (format 1.0) bytes of a C-order array of shape `(height, width)`.
fn npy_bytes(descr: &str, height: u32, width: u32, data: &[u8]) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({height}, {width}), }}");
    // Magic (6) + version (2) + header length (2) + header + '\n', padded to a multiple of 64.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// `.npy` bytes of the costs as little-endian `float32`, shape `(height, width)`.
pub(crate) fn npy_f32_bytes(raster: &Costmap) -> Vec<u8> {
    let data: Vec<u8> = raster
        .costs()
        .iter()
        .flat_map(|c| c.to_le_bytes())
        .collect();
    npy_bytes("<f4", raster.height(), raster.width(), &data)
}

/// `.npy` bytes of `uint8` values, shape `(height, width)`.
pub(crate) fn npy_u8_bytes(width: u32, height: u32, values: &[u8]) -> Vec<u8> {
    npy_bytes("|u1", height, width, values)
}

/// Binary PGM (P5, maxval 255) bytes; row 0 is the top row, as map_server expects.
pub(crate) fn pgm_bytes(width: u32, height: u32, values: &[u8]) -> Vec<u8> {
    let mut out = format!("P5\n{width} {height}\n255\n").into_bytes();
    out.extend_from_slice(values);
    out
}

/// The map_server YAML for a PGM written by [`write_costmap`] (mode `scale`, see `docs/CLI.md`).
pub(crate) fn map_server_yaml(image_file_name: &str, cfg: &ExportConfig) -> String {
    format!(
        "# ROS map_server map written by `spacer costmap`.\n\
         # Occupancy = 100 * cost (costs clamped to [0, 1]); see docs/CLI.md.\n\
         # For a graded Nav2 static layer set `trinary_costmap: false` on it.\n\
         image: {image_file_name}\n\
         mode: scale\n\
         resolution: {}\n\
         origin: [{}, {}, {}]\n\
         negate: 0\n\
         occupied_thresh: 1.0\n\
         free_thresh: 0.0\n",
        cfg.resolution_m, cfg.origin[0], cfg.origin[1], cfg.origin[2]
    )
}

/// The files of a costmap export: `(extension, bytes)`, the main file first (a map_server PGM is
/// followed by its YAML, which names `file_name`).
fn encode_costmap(
    format: ExportFormat,
    file_name: &str,
    raster: &Costmap,
    cfg: &ExportConfig,
) -> Result<Vec<(&'static str, Vec<u8>)>> {
    cfg.check()?;
    let (w, h) = (raster.width(), raster.height());
    Ok(match (format, cfg.nav2) {
        (ExportFormat::Png, false) => vec![("png", png16_bytes(raster)?)],
        (ExportFormat::Png, true) => {
            let values = nav2_costs(raster, cfg)?;
            vec![("png", encode_gray_png(w, h, Some(&values), None)?)]
        }
        (ExportFormat::Npy, false) => vec![("npy", npy_f32_bytes(raster))],
        (ExportFormat::Npy, true) => vec![("npy", npy_u8_bytes(w, h, &nav2_costs(raster, cfg)?))],
        (ExportFormat::Pgm, true) => vec![("pgm", pgm_bytes(w, h, &nav2_costs(raster, cfg)?))],
        (ExportFormat::Pgm, false) => {
            // map_server (negate 0): occupancy = 1 - pixel / 255, so pixel = 255 * (1 - occupancy).
            // A PGM in scale mode cannot mark cells unknown; unknown cells are written as
            // lethal (occupancy 100), the safe side.
            let values: Vec<u8> = occupancy_percent(raster, cfg)
                .into_iter()
                .map(|p| {
                    let occupancy = f64::from(p.unwrap_or(100)) / 100.0;
                    (255.0 * (1.0 - occupancy)).round() as u8
                })
                .collect();
            vec![
                ("pgm", pgm_bytes(w, h, &values)),
                ("yaml", map_server_yaml(file_name, cfg).into_bytes()),
            ]
        }
    })
}

/// The files of the export to `path` (a `.pgm` also names a `.yaml` beside it unless
/// `cfg.nav2`), in memory: `(target, bytes)`, the main file first; [`write_all_atomic`]
/// writes them.
pub fn costmap_files(
    path: &Path,
    raster: &Costmap,
    cfg: &ExportConfig,
) -> Result<Vec<(PathBuf, Vec<u8>)>> {
    let format = ExportFormat::from_path(path)?;
    cfg.check()?;
    if format == ExportFormat::Npy
        && !cfg.nav2
        && raster.costs().iter().all(|c| c.is_finite() && *c >= 0.0)
    {
        // spacer-plan's writer, so that its reader and this file always agree.
        let grid = spacer_plan::CostGrid::new(
            raster.width() as usize,
            raster.height() as usize,
            raster.costs().to_vec(),
            cfg.resolution_m,
        )
        .map_err(|source| Error::PlanSettings {
            field: "costmap",
            source,
        })?;
        return Ok(vec![(path.to_path_buf(), grid.npy_bytes())]);
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let files = encode_costmap(format, &name, raster, cfg)?;
    Ok(files
        .into_iter()
        .enumerate()
        .map(|(i, (ext, bytes))| {
            let target = if i == 0 {
                path.to_path_buf()
            } else {
                path.with_extension(ext)
            };
            (target, bytes)
        })
        .collect())
}

/// Checks output paths before any work: each names a known format (`.png`, `.npy` or `.pgm`)
/// and no two name the same file.
pub fn check_outputs(paths: &[PathBuf]) -> Result<()> {
    let mut seen = std::collections::BTreeSet::new();
    for path in paths {
        let format = ExportFormat::from_path(path)?;
        let mut targets = vec![path.clone()];
        if format == ExportFormat::Pgm {
            targets.push(path.with_extension("yaml"));
        }
        for t in targets {
            if !seen.insert(t.clone()) {
                return Err(Error::invalid(
                    "--out",
                    format!("{} is written twice; give each output once", t.display()),
                ));
            }
        }
    }
    Ok(())
}

/// Writes the costmap to `path` in the format its extension names (`.png`, `.npy`, `.pgm`),
/// atomically; returns every file written (a `.pgm` also writes a `.yaml` beside it unless
/// `cfg.nav2`).
pub fn write_costmap(path: &Path, raster: &Costmap, cfg: &ExportConfig) -> Result<Vec<PathBuf>> {
    write_costmaps(std::slice::from_ref(&path.to_path_buf()), raster, cfg)
}

/// Writes the costmap to every path in `paths` (see [`write_costmap`]), all or nothing: every
/// file is encoded and written to a temporary file beside its target first, and only when all
/// of them succeeded are they renamed into place.
pub fn write_costmaps(
    paths: &[PathBuf],
    raster: &Costmap,
    cfg: &ExportConfig,
) -> Result<Vec<PathBuf>> {
    check_outputs(paths)?;
    let mut files = Vec::new();
    for path in paths {
        files.extend(costmap_files(path, raster, cfg)?);
    }
    write_all_atomic(&files)?;
    Ok(files.into_iter().map(|(p, _)| p).collect())
}

/// Writes each `(path, bytes)` to a temporary file beside its path, then renames them all
/// into place; when any write fails, every temporary file is removed and no target changes.
pub fn write_all_atomic(files: &[(PathBuf, Vec<u8>)]) -> Result<()> {
    for (path, _) in files {
        if path.file_name().is_none() {
            return Err(Error::invalid(
                "output",
                format!("{} is not a file path", path.display()),
            ));
        }
        if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| Error::io("create directory", dir, e))?;
        }
    }
    Ok(spacer_io::write_all_atomic(files)?)
}

/// One export file in memory, for a download: `file_name` is `NAME.png`, `NAME.npy`, `NAME.pgm`
/// or `NAME.yaml` (the map_server YAML that goes with `NAME.pgm`). Returns the content type and
/// the bytes.
pub(crate) fn write_costmap_bytes(
    file_name: &str,
    raster: &Costmap,
    cfg: &ExportConfig,
) -> Result<(&'static str, Vec<u8>)> {
    let path = Path::new(file_name);
    let is_yaml = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("yaml"));
    let main = if is_yaml {
        path.with_extension("pgm")
    } else {
        path.to_path_buf()
    };
    let format = ExportFormat::from_path(&main)?;
    let main_name = main
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let files = encode_costmap(format, &main_name, raster, cfg)?;
    let wanted = if is_yaml { "yaml" } else { files[0].0 };
    let (ext, bytes) = files
        .into_iter()
        .find(|(ext, _)| *ext == wanted)
        .ok_or_else(|| {
            Error::invalid(
                "export",
                "a .yaml goes only with a map_server .pgm (not with --nav2)",
            )
        })?;
    let content_type = match ext {
        "png" => "image/png",
        "yaml" => "text/yaml; charset=utf-8",
        _ => "application/octet-stream",
    };
    Ok((content_type, bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raster(costs: Vec<f32>, w: u32) -> Costmap {
        let h = costs.len() as u32 / w;
        Costmap::new(w, h, costs).expect("raster")
    }

    #[test]
    fn nav2_mapping_covers_free_graded_lethal_unknown() {
        let r = raster(vec![0.0, 0.5, 1.0, 0.9, f32::NAN, -3.0], 6);
        let cfg = ExportConfig {
            lethal_cost: Some(0.95),
            ..ExportConfig::default()
        };
        assert_eq!(
            nav2_costs(&r, &cfg).expect("nav2"),
            vec![0, 126, 254, 227, 255, 0]
        );
    }

    #[test]
    fn nav2_inscribed_ring_around_lethal() {
        let mut costs = vec![0.1f32; 25];
        costs[12] = 1.0;
        let r = raster(costs, 5);
        let cfg = ExportConfig {
            lethal_cost: Some(1.0),
            inscribed_radius_m: 0.1,
            resolution_m: 0.1,
            ..ExportConfig::default()
        };
        let v = nav2_costs(&r, &cfg).expect("nav2");
        assert_eq!(v[12], NAV2_LETHAL);
        for i in [7, 11, 13, 17] {
            assert_eq!(v[i], NAV2_INSCRIBED, "cell {i}");
        }
        assert_eq!(v[6], 25, "diagonal is outside a 1-cell radius");
    }

    #[test]
    fn npy_header_is_aligned_and_parsable() {
        let r = raster(vec![0.25; 6], 3);
        let b = npy_f32_bytes(&r);
        let header_len = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + header_len]).expect("ascii");
        assert!(header.contains("'shape': (2, 3)"), "{header}");
        assert_eq!(b.len(), 10 + header_len + 6 * 4);
        assert_eq!(
            &b[10 + header_len..10 + header_len + 4],
            &0.25f32.to_le_bytes()
        );
    }

    #[test]
    fn png16_round_trips_through_image_crate() {
        let r = raster(vec![0.0, 1.0, 0.5, 2.0], 2);
        let png = png16_bytes(&r).expect("png");
        let img = image::load_from_memory(&png).expect("decode").into_luma16();
        assert_eq!(img.as_raw(), &vec![0u16, 65535, 32768, 65535]);
    }

    #[test]
    fn unknown_extension_is_a_clear_error() {
        let err = ExportFormat::from_path(Path::new("x.tiff")).expect_err("tiff");
        assert!(err.to_string().contains(".npy"), "{err}");
    }
}
