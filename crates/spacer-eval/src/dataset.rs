//! Loading the labelled evaluation sets (`images/`, `labels/`, `legend.tsv`,
//! `preferences.json`) at a working resolution.

use std::path::{Path, PathBuf};

use image::{GrayImage, RgbImage};

use crate::error::{Error, Result};
use crate::legend::{Legend, IGNORE_LABEL};
use crate::preferences::{Environment, SetPreferences};

/// One labelled image at the working resolution.
#[derive(Debug, Clone)]
pub(crate) struct EvalImage {
    /// The file stem (`Tile1_image_part_001`).
    pub stem: String,
    /// The RGB image at the working resolution.
    pub image: RgbImage,
    /// Class ids per pixel at the working resolution, [`IGNORE_LABEL`] where unlabelled.
    pub labels: GrayImage,
}

/// One evaluation set.
#[derive(Debug, Clone)]
pub(crate) struct EvalSet {
    /// The directory name (`aerial-dubai`).
    pub name: String,
    /// Its legend.
    pub legend: Legend,
    /// Its `preferences.json`, validated against the legend.
    pub preferences: SetPreferences,
    /// Its images, sorted by stem.
    pub images: Vec<EvalImage>,
}

/// How to load a set.
#[derive(Debug, Clone)]
pub(crate) struct LoadConfig {
    /// Longest side of the working resolution in pixels (images are only ever downscaled);
    /// both sides are then rounded down to a multiple of 8 (the autoencoder's stride).
    pub max_side: u32,
    /// Load at most this many images (sorted by stem), spread evenly over the groups.
    pub limit: Option<usize>,
}

impl Default for LoadConfig {
    fn default() -> Self {
        LoadConfig {
            max_side: 256,
            limit: None,
        }
    }
}

/// The names of the subdirectories of `root` that hold `images/`, `labels/` and `legend.tsv`,
/// sorted. (Each must also hold a `preferences.json`; [`load_set`] says so when it does not.)
pub(crate) fn discover_sets(root: &Path) -> Result<Vec<String>> {
    let entries = std::fs::read_dir(root).map_err(|e| Error::io(root, e))?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(root, e))?;
        let path = entry.path();
        if path.join("legend.tsv").is_file()
            && path.join("images").is_dir()
            && path.join("labels").is_dir()
        {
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

/// The group of an image: the first of the set's environments whose prefix its stem starts
/// with, else the set name.
pub(crate) fn group_of(set: &str, environments: &[Environment], stem: &str) -> String {
    environments
        .iter()
        .find(|e| e.contains(stem))
        .map_or_else(|| set.to_string(), |e| e.name.clone())
}

/// Loads one set from `root/name`: its legend, its `preferences.json` (which classes are
/// ignored and which is cropped from the top), and its images and labels.
pub(crate) fn load_set(root: &Path, name: &str, cfg: &LoadConfig) -> Result<EvalSet> {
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
    let preferences = SetPreferences::read(&dir, &legend)?;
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
    let stems = select_spread(stems, cfg.limit, |(stem, _)| {
        group_of(name, &preferences.environments, stem)
    });
    let mut ignore_ids: Vec<u8> = Vec::new();
    for n in &preferences.ignore {
        if let Some(c) = legend.by_name(n) {
            ignore_ids.push(c.id);
        }
    }
    let crop_id = preferences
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
            stem,
            image,
            labels,
        });
    }
    Ok(EvalSet {
        name: name.to_string(),
        legend,
        preferences,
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
pub(crate) fn working_size(w: u32, h: u32, max_side: u32) -> (u32, u32) {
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
pub(crate) fn to_working_resolution(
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
pub(crate) fn resize_labels_nearest(labels: &GrayImage, nw: u32, nh: u32) -> GrayImage {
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
        let envs: Vec<Environment> = (1..=4)
            .map(|i| Environment {
                name: format!("E{i}"),
                prefix: format!("Tile{i}"),
            })
            .collect();
        let items: Vec<(String, u32)> = (0..12)
            .map(|i| (format!("Tile{}_image_part_{:03}", i / 3 + 1, i % 3), i))
            .collect();
        let picked = select_spread(items, Some(4), |(s, _)| group_of("d", &envs, s));
        let groups: Vec<String> = picked
            .iter()
            .map(|(s, _)| group_of("d", &envs, s))
            .collect();
        assert_eq!(groups, vec!["E1", "E2", "E3", "E4"]);
        assert_eq!(group_of("d", &envs, "Other_001"), "d");
    }

    #[test]
    fn a_set_reads_its_preferences_and_needs_them() {
        let root = tempfile::tempdir().expect("temp dir");
        let dir = root.path().join("mine");
        for sub in ["images", "labels"] {
            std::fs::create_dir_all(dir.join(sub)).expect("mkdir");
        }
        std::fs::write(
            dir.join("legend.tsv"),
            "id\tname\tr\tg\tb\n0\troad\t0\t0\t0\n1\tgrass\t0\t0\t0\n2\tsky\t0\t0\t0\n",
        )
        .expect("legend");
        for stem in ["A_001", "B_001"] {
            RgbImage::new(32, 32)
                .save(dir.join("images").join(format!("{stem}.png")))
                .expect("image");
            GrayImage::from_fn(32, 32, |x, y| {
                image::Luma([if y < 4 { 2 } else { (x / 16) as u8 }])
            })
            .save(dir.join("labels").join(format!("{stem}.png")))
            .expect("labels");
        }
        // A folder without images/ or labels/ is not a set.
        std::fs::create_dir_all(root.path().join("notes")).expect("mkdir");
        std::fs::write(root.path().join("notes/legend.tsv"), "0\tx\t0\t0\t0\n").expect("w");
        assert_eq!(discover_sets(root.path()).expect("sets"), vec!["mine"]);
        let err = load_set(root.path(), "mine", &LoadConfig::default()).expect_err("no prefs");
        assert!(matches!(err, Error::MissingPreferences { .. }), "{err}");
        assert!(err.to_string().contains("mine/preferences.json"), "{err}");
        std::fs::write(
            dir.join("preferences.json"),
            r#"{"version": 1, "ignore": ["sky"], "crop_top_class": null,
                "orderings": {"P1": ["road", "grass"]},
                "environments": [{"name": "V1", "prefix": "B"}]}"#,
        )
        .expect("prefs");
        let set = load_set(root.path(), "mine", &LoadConfig::default()).expect("set");
        assert_eq!(
            set.preferences.ordering_list()[0].classes,
            vec!["road", "grass"]
        );
        let groups: Vec<String> = set
            .images
            .iter()
            .map(|i| group_of("mine", &set.preferences.environments, &i.stem))
            .collect();
        assert_eq!(groups, vec!["mine", "V1"]);
        // The sky is ignored.
        assert!(set.images[0].labels.pixels().all(|p| p.0[0] != 2));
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
