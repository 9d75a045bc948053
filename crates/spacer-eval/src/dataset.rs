//! Loading the real labelled evaluation sets (`images/`, `labels/`, `legend.tsv`) at a working
//! resolution.

use std::path::{Path, PathBuf};

use image::{GrayImage, RgbImage};

use crate::error::{Error, Result};

/// The label value that marks pixels without a class.
pub const IGNORE_LABEL: u8 = 255;

/// One class of a set's legend.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClassInfo {
    /// The class id as stored in the label images.
    pub id: u8,
    /// The class name (`road`, `low_vegetation`, ...).
    pub name: String,
    /// The display colour of the legend.
    pub color: [u8; 3],
}

/// The classes of one evaluation set.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Legend {
    /// Classes in the order of the file.
    pub classes: Vec<ClassInfo>,
}

impl Legend {
    /// Parses a `legend.tsv` (header `id name r g b`, tab separated).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let bad = |reason: String| Error::BadDataset {
            path: path.to_path_buf(),
            reason,
        };
        let mut classes = Vec::new();
        for (line_idx, line) in text.lines().enumerate() {
            let line = line.trim_end_matches('\r');
            if line.trim().is_empty() || (line_idx == 0 && line.starts_with("id")) {
                continue;
            }
            let fields: Vec<&str> = line.split('\t').collect();
            if fields.len() < 5 {
                return Err(bad(format!(
                    "line {}: expected 5 tab-separated fields (id name r g b), found {}",
                    line_idx + 1,
                    fields.len()
                )));
            }
            let num = |s: &str, what: &str| -> Result<u8> {
                s.trim().parse::<u8>().map_err(|_| {
                    bad(format!(
                        "line {}: {what} `{s}` is not an integer in 0..=255",
                        line_idx + 1
                    ))
                })
            };
            let id = num(fields[0], "id")?;
            if id == IGNORE_LABEL {
                return Err(bad(format!(
                    "line {}: id 255 is reserved for ignored pixels",
                    line_idx + 1
                )));
            }
            if classes.iter().any(|c: &ClassInfo| c.id == id) {
                return Err(bad(format!("line {}: duplicate id {id}", line_idx + 1)));
            }
            classes.push(ClassInfo {
                id,
                name: fields[1].trim().to_string(),
                color: [
                    num(fields[2], "r")?,
                    num(fields[3], "g")?,
                    num(fields[4], "b")?,
                ],
            });
        }
        if classes.is_empty() {
            return Err(bad("the legend lists no class".into()));
        }
        Ok(Legend { classes })
    }

    /// The class with this id.
    pub fn by_id(&self, id: u8) -> Option<&ClassInfo> {
        self.classes.iter().find(|c| c.id == id)
    }

    /// The class with this name.
    pub fn by_name(&self, name: &str) -> Option<&ClassInfo> {
        self.classes.iter().find(|c| c.name == name)
    }
}

/// One labelled image at the working resolution.
#[derive(Debug, Clone)]
pub struct EvalImage {
    /// The file stem (`Tile1_image_part_001`).
    pub stem: String,
    /// The group the image belongs to: the large tile for Dubai (`Tile1`), else the set name.
    pub group: String,
    /// The RGB image at the working resolution.
    pub image: RgbImage,
    /// Class ids per pixel at the working resolution, [`IGNORE_LABEL`] where unlabelled.
    pub labels: GrayImage,
    /// The size of the original file (width, height) before cropping and downscaling.
    pub original_size: (u32, u32),
}

/// One evaluation set.
#[derive(Debug, Clone)]
pub struct EvalSet {
    /// The directory name (`aerial-dubai`).
    pub name: String,
    /// Its legend.
    pub legend: Legend,
    /// Its images, sorted by stem.
    pub images: Vec<EvalImage>,
}

/// How to load a set.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// Longest side of the working resolution in pixels (images are only ever downscaled);
    /// both sides are then rounded down to a multiple of 8 (the autoencoder's stride).
    pub max_side: u32,
    /// Load at most this many images (sorted by stem), spread evenly over the groups.
    pub limit: Option<usize>,
    /// Class names whose pixels are treated as ignored (e.g. `unlabeled`, `sky`).
    pub ignore_names: Vec<String>,
    /// A class name whose rows are cropped from the top of the image where they are the
    /// majority (the paper crops the sky from RELLIS-3D); `None` crops nothing.
    pub crop_top_class: Option<String>,
}

impl Default for LoadConfig {
    fn default() -> Self {
        LoadConfig {
            max_side: 256,
            limit: None,
            ignore_names: vec!["unlabeled".into()],
            crop_top_class: None,
        }
    }
}

/// The names of the subdirectories of `root` that hold a `legend.tsv`, sorted.
pub fn discover_sets(root: &Path) -> Result<Vec<String>> {
    let entries = std::fs::read_dir(root).map_err(|e| Error::io(root, e))?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(root, e))?;
        let path = entry.path();
        if path.join("legend.tsv").is_file() {
            if let Some(name) = path.file_name().and_then(|n| n.to_str()) {
                names.push(name.to_string());
            }
        }
    }
    names.sort();
    if names.is_empty() {
        return Err(Error::NoEvalData {
            path: root.to_path_buf(),
        });
    }
    Ok(names)
}

/// The group of an image: the part of a Dubai stem before `_image_part`, else the set name.
pub fn group_of(set: &str, stem: &str) -> String {
    match stem.find("_image_part") {
        Some(pos) => stem[..pos].to_string(),
        None => set.to_string(),
    }
}

/// Loads one set from `root/name`.
pub fn load_set(root: &Path, name: &str, cfg: &LoadConfig) -> Result<EvalSet> {
    if cfg.max_side < 16 {
        return Err(Error::Config(format!(
            "working resolution {} is too small: use at least 16 pixels",
            cfg.max_side
        )));
    }
    let dir = root.join(name);
    let legend_path = dir.join("legend.tsv");
    let legend_text =
        std::fs::read_to_string(&legend_path).map_err(|e| Error::io(&legend_path, e))?;
    let legend = Legend::parse(&legend_text, &legend_path)?;
    let images_dir = dir.join("images");
    let labels_dir = dir.join("labels");
    let mut stems = Vec::new();
    let entries = std::fs::read_dir(&images_dir).map_err(|e| Error::io(&images_dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(&images_dir, e))?;
        let path = entry.path();
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        if matches!(ext.as_deref(), Some("jpg" | "jpeg" | "png")) {
            if let Some(stem) = path.file_stem().and_then(|s| s.to_str()) {
                stems.push((stem.to_string(), path.clone()));
            }
        }
    }
    stems.sort();
    if stems.is_empty() {
        return Err(Error::BadDataset {
            path: images_dir,
            reason: "no .jpg or .png image".into(),
        });
    }
    let stems = select_spread(stems, cfg.limit, |(stem, _)| group_of(name, stem));
    let mut ignore_ids: Vec<u8> = Vec::new();
    for n in &cfg.ignore_names {
        if let Some(c) = legend.by_name(n) {
            ignore_ids.push(c.id);
        }
    }
    let crop_id = cfg
        .crop_top_class
        .as_deref()
        .and_then(|n| legend.by_name(n))
        .map(|c| c.id);
    let mut images = Vec::with_capacity(stems.len());
    for (stem, image_path) in stems {
        let label_path = labels_dir.join(format!("{stem}.png"));
        if !label_path.is_file() {
            return Err(Error::BadDataset {
                path: label_path,
                reason: format!("image {stem} has no label file"),
            });
        }
        let image = image::open(&image_path)
            .map_err(|source| Error::Image {
                path: image_path.clone(),
                source,
            })?
            .to_rgb8();
        let labels = image::open(&label_path)
            .map_err(|source| Error::Image {
                path: label_path.clone(),
                source,
            })?
            .to_luma8();
        if image.dimensions() != labels.dimensions() {
            return Err(Error::BadDataset {
                path: label_path,
                reason: format!(
                    "label is {:?} but the image is {:?}",
                    labels.dimensions(),
                    image.dimensions()
                ),
            });
        }
        let original_size = image.dimensions();
        let mut labels = labels;
        for p in labels.pixels_mut() {
            let id = p.0[0];
            if id != IGNORE_LABEL && (legend.by_id(id).is_none() || ignore_ids.contains(&id)) {
                p.0[0] = IGNORE_LABEL;
            }
        }
        let (image, labels) = match crop_id {
            Some(id) => crop_top_rows(image, labels, id),
            None => (image, labels),
        };
        let (image, mut labels) = to_working_resolution(&image, &labels, cfg.max_side);
        if let Some(id) = crop_id {
            for p in labels.pixels_mut() {
                if p.0[0] == id {
                    p.0[0] = IGNORE_LABEL;
                }
            }
        }
        images.push(EvalImage {
            group: group_of(name, &stem),
            stem,
            image,
            labels,
            original_size,
        });
    }
    Ok(EvalSet {
        name: name.to_string(),
        legend,
        images,
    })
}

/// Keeps at most `limit` items, taking them round-robin over groups so that every group is
/// represented (deterministic: items stay in their sorted order within a group).
fn select_spread<T>(items: Vec<T>, limit: Option<usize>, group: impl Fn(&T) -> String) -> Vec<T> {
    let Some(limit) = limit else { return items };
    if items.len() <= limit {
        return items;
    }
    let mut groups: Vec<(String, Vec<T>)> = Vec::new();
    for item in items {
        let g = group(&item);
        match groups.iter_mut().find(|(name, _)| *name == g) {
            Some((_, v)) => v.push(item),
            None => groups.push((g, vec![item])),
        }
    }
    let mut iters: Vec<std::vec::IntoIter<T>> =
        groups.into_iter().map(|(_, v)| v.into_iter()).collect();
    let mut out = Vec::with_capacity(limit);
    while out.len() < limit {
        let mut any = false;
        for it in iters.iter_mut() {
            if out.len() == limit {
                break;
            }
            if let Some(x) = it.next() {
                out.push(x);
                any = true;
            }
        }
        if !any {
            break;
        }
    }
    out
}

/// Removes the top rows down to the last row in which `class_id` is the majority.
fn crop_top_rows(image: RgbImage, labels: GrayImage, class_id: u8) -> (RgbImage, GrayImage) {
    let (w, h) = labels.dimensions();
    let mut last_majority = None;
    for y in 0..h {
        let count = (0..w)
            .filter(|&x| labels.get_pixel(x, y).0[0] == class_id)
            .count();
        if count * 2 > w as usize {
            last_majority = Some(y);
        }
    }
    let Some(last) = last_majority else {
        return (image, labels);
    };
    let top = last + 1;
    if top + 16 >= h {
        return (image, labels);
    }
    let new_h = h - top;
    let image = image::imageops::crop_imm(&image, 0, top, w, new_h).to_image();
    let labels = image::imageops::crop_imm(&labels, 0, top, w, new_h).to_image();
    (image, labels)
}

/// The working size for an image of `(w, h)`: the long side at most `max_side`, both sides
/// multiples of 8.
pub fn working_size(w: u32, h: u32, max_side: u32) -> (u32, u32) {
    let long = w.max(h) as f64;
    let scale = if long > max_side as f64 {
        max_side as f64 / long
    } else {
        1.0
    };
    let round8 = |v: f64| (((v.round() as u32) / 8) * 8).max(8);
    (round8(w as f64 * scale), round8(h as f64 * scale))
}

/// Resizes an image (triangle filter, area-aware when downscaling) and its labels (nearest
/// neighbour) to the working size.
pub fn to_working_resolution(
    image: &RgbImage,
    labels: &GrayImage,
    max_side: u32,
) -> (RgbImage, GrayImage) {
    let (w, h) = image.dimensions();
    let (nw, nh) = working_size(w, h, max_side);
    if (nw, nh) == (w, h) {
        return (image.clone(), labels.clone());
    }
    let image = image::imageops::resize(image, nw, nh, image::imageops::FilterType::Triangle);
    let labels = resize_labels_nearest(labels, nw, nh);
    (image, labels)
}

/// Nearest-neighbour resize of a label image, sampling at pixel centres.
pub fn resize_labels_nearest(labels: &GrayImage, nw: u32, nh: u32) -> GrayImage {
    let (w, h) = labels.dimensions();
    GrayImage::from_fn(nw, nh, |x, y| {
        let sx = (((x as f64 + 0.5) * w as f64 / nw as f64) as u32).min(w - 1);
        let sy = (((y as f64 + 0.5) * h as f64 / nh as f64) as u32).min(h - 1);
        *labels.get_pixel(sx, sy)
    })
}

/// Where to look for the evaluation sets: the flag, then `SPACER_EVAL_DIR`, then
/// `../shared/eval` beside the workspace.
pub fn resolve_eval_dir(flag: Option<&Path>, workspace_root: &Path) -> PathBuf {
    if let Some(p) = flag {
        return p.to_path_buf();
    }
    if let Some(p) = std::env::var_os("SPACER_EVAL_DIR") {
        return PathBuf::from(p);
    }
    workspace_root.join("../shared/eval")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legend_parses_and_rejects() {
        let ok = "id\tname\tr\tg\tb\n0\troad\t1\t2\t3\n4\twater\t0\t0\t255\n";
        let l = Legend::parse(ok, Path::new("x")).expect("valid legend");
        assert_eq!(l.classes.len(), 2);
        assert_eq!(l.by_name("water").map(|c| c.id), Some(4));
        assert!(Legend::parse("id\tname\n0\troad\n", Path::new("x")).is_err());
        assert!(Legend::parse("0\ta\t1\t2\t3\n0\tb\t1\t2\t3\n", Path::new("x")).is_err());
        assert!(Legend::parse("255\ta\t1\t2\t3\n", Path::new("x")).is_err());
        assert!(Legend::parse("id\tname\tr\tg\tb\n", Path::new("x")).is_err());
    }

    #[test]
    fn working_size_is_multiple_of_8_and_bounded() {
        for &(w, h) in &[(797, 644), (1024, 1024), (512, 512), (509, 544), (100, 30)] {
            let (nw, nh) = working_size(w, h, 256);
            assert!(nw % 8 == 0 && nh % 8 == 0);
            assert!(nw <= 256 && nh <= 256, "{nw}x{nh}");
        }
        assert_eq!(working_size(1024, 640, 256), (256, 160));
    }

    #[test]
    fn spread_selection_covers_groups() {
        let items: Vec<(String, u32)> = (0..12)
            .map(|i| (format!("Tile{}_image_part_{:03}", i / 3 + 1, i % 3), i))
            .collect();
        let picked = select_spread(items, Some(4), |(s, _)| group_of("d", s));
        let groups: Vec<String> = picked.iter().map(|(s, _)| group_of("d", s)).collect();
        assert_eq!(groups, vec!["Tile1", "Tile2", "Tile3", "Tile4"]);
    }

    #[test]
    fn crop_removes_sky_rows() {
        let labels = GrayImage::from_fn(10, 40, |_, y| image::Luma([if y < 10 { 7 } else { 1 }]));
        let image = RgbImage::new(10, 40);
        let (im, lb) = crop_top_rows(image, labels, 7);
        assert_eq!(im.height(), 30);
        assert!(lb.pixels().all(|p| p.0[0] == 1));
    }
}
