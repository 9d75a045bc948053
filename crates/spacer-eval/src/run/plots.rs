//! The run's figures: the strength sweep, the qualitative comparison and each kept
//! deployment's paths.

use std::path::{Path, PathBuf};

use image::RgbImage;
use spacer_prefs::BradleyTerry;

use super::config::EvalConfig;
use super::q2::QualitativeCase;
use super::shared::{rng_for, run_methods, Inputs, Prepared, Timer};
use crate::clicks::ContextLength;
use crate::dataset::EvalSet;
use crate::error::Result;
use crate::figures;
use crate::methods::{MethodId, MethodSet};
use crate::question::Question;
use crate::settings::{PreferenceSetting, FIGURE_SWEEP_STRENGTHS};

/// The figures (with Q2, whose deployments they show): the strength sweep, the qualitative
/// comparison and each kept deployment's paths.
pub(super) fn write_figures(
    inputs: &Inputs<'_>,
    cases: &[QualitativeCase],
) -> Result<Vec<PathBuf>> {
    let cfg = inputs.cfg;
    let fig_dir = cfg.out_dir.join("figures");
    let mut figure_files = Vec::new();
    if cfg.questions.contains(&Question::Q2) {
        if let Some(f) =
            strength_sweep_figure(cfg, inputs.methods, inputs.sets, &inputs.bt, &fig_dir)?
        {
            figure_files.push(f);
        }
    }
    if !cases.is_empty() {
        figure_files.push(qualitative_figure(cases, inputs.available, &fig_dir)?);
        for c in cases {
            figure_files.push(paths_figure(c, &fig_dir)?);
        }
    }
    Ok(figure_files)
}

/// Rows: orderings P1..P3; columns: strengths of the first pair. SPACER, or nearest patch when
/// no checkpoint exists.
fn strength_sweep_figure(
    cfg: &EvalConfig,
    methods: &MethodSet<'_>,
    sets: &[(EvalSet, Vec<Prepared>)],
    bt: &BradleyTerry,
    dir: &Path,
) -> Result<Option<PathBuf>> {
    let pick = sets
        .iter()
        .find(|(s, p)| s.name == "aerial-potsdam" && !p.is_empty())
        .or_else(|| sets.iter().find(|(_, p)| !p.is_empty()));
    let Some((set, prepared)) = pick else {
        return Ok(None);
    };
    let orderings = set.preferences.ordering_list();
    let p = &prepared[0];
    let method = if methods.anchor.is_some() {
        MethodId::Spacer
    } else {
        MethodId::NearestPatch
    };
    let mut rows = Vec::new();
    let mut row_labels = Vec::new();
    let mut timer = Timer::default();
    for ordering in &orderings {
        let mut row = vec![p.image.image.clone()];
        for &s in &FIGURE_SWEEP_STRENGTHS {
            let setting = PreferenceSetting::sweep(ordering, s);
            let costs = setting.class_costs(&set.legend, bt)?;
            // The same seed for every strength: the same clicks, only the strength changes.
            let label = format!("sweep/{}/{}/{}", set.name, ordering.name, p.image.stem);
            let outs = run_methods(
                methods,
                p,
                &costs,
                ContextLength::Chain,
                &mut rng_for(cfg.seed, &label),
                &[method],
                &mut timer,
            )?;
            let (w, h) = p.image.image.dimensions();
            let tile = match outs.and_then(|(_, o)| o.into_iter().next()) {
                Some(o) => {
                    let min = o.costs.iter().cloned().fold(f32::INFINITY, f32::min);
                    let max = o.costs.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                    let r = (max - min).max(1e-9);
                    let unit: Vec<f32> = o.costs.iter().map(|c| (c - min) / r).collect();
                    figures::costmap_image(&unit, w, h)
                }
                None => RgbImage::from_pixel(w, h, image::Rgb([128, 128, 128])),
            };
            row.push(tile);
        }
        let first_two = ordering
            .classes
            .iter()
            .take(2)
            .cloned()
            .collect::<Vec<_>>()
            .join(" < ");
        row_labels.push(format!("{} {}", ordering.name, first_two));
        rows.push(row);
    }
    let mut col_labels = vec!["IMAGE".to_string()];
    col_labels.extend(FIGURE_SWEEP_STRENGTHS.iter().map(|s| format!("S={s:.2}")));
    let (w, h) = p.image.image.dimensions();
    let grid = figures::Grid {
        rows,
        row_labels,
        col_labels,
        tile_w: 192,
        tile_h: (192 * h / w).max(32),
        caption: format!(
            "{} {}: strength of the first pair swept, others {:.2}; {}",
            set.name,
            p.image.stem,
            crate::settings::SWEEP_BASE_STRENGTH,
            method.short()
        ),
    };
    let path = dir.join("strength_sweep.png");
    figures::save_png_atomic(&grid.render(), &path)?;
    Ok(Some(path))
}

fn path_points(path: &[(usize, usize)], plan: (usize, usize), size: (u32, u32)) -> Vec<(f32, f32)> {
    let sx = size.0 as f32 / plan.0 as f32;
    let sy = size.1 as f32 / plan.1 as f32;
    path.iter()
        .map(|&(x, y)| ((x as f32 + 0.5) * sx, (y as f32 + 0.5) * sy))
        .collect()
}

const WHITE: image::Rgb<u8> = image::Rgb([255, 255, 255]);

const RED: image::Rgb<u8> = image::Rgb([230, 30, 30]);

fn method_color(m: MethodId) -> image::Rgb<u8> {
    match m {
        MethodId::Oracle => image::Rgb([160, 160, 160]),
        MethodId::Spacer => image::Rgb([230, 30, 30]),
        MethodId::SpacerPaper => image::Rgb([150, 60, 200]),
        MethodId::SpacerRefined => image::Rgb([120, 0, 40]),
        MethodId::OrderingOnly => image::Rgb([255, 140, 0]),
        MethodId::NearestPatch => image::Rgb([30, 144, 255]),
        MethodId::NearestColour => image::Rgb([120, 200, 60]),
        MethodId::SegWeighted => image::Rgb([200, 0, 200]),
        MethodId::SegArgmax => image::Rgb([0, 200, 200]),
    }
}

/// Rows: environments; columns: image, ground truth, each method; white = ground-truth path,
/// red = the method's path.
fn qualitative_figure(
    cases: &[QualitativeCase],
    available: &[MethodId],
    dir: &Path,
) -> Result<PathBuf> {
    let mut rows = Vec::new();
    let mut row_labels = Vec::new();
    for c in cases {
        let (w, h) = c.size;
        let gt_pts = path_points(&c.gt_path, c.plan_size, c.size);
        let s = path_points(&[c.start, c.goal], c.plan_size, c.size);
        let mut row = Vec::new();
        let mut img = c.image.clone();
        figures::draw_path(&mut img, &gt_pts, 2.0, WHITE);
        figures::draw_endpoints(&mut img, s[0], s[1], 3.0);
        row.push(img);
        let mut gt = figures::costmap_image(&c.gt, w, h);
        figures::draw_path(&mut gt, &gt_pts, 2.0, WHITE);
        figures::draw_endpoints(&mut gt, s[0], s[1], 3.0);
        row.push(gt);
        for m in available {
            let mut tile = match c.maps.iter().find(|(mm, _)| mm == m) {
                Some((_, map)) => figures::costmap_image(map, w, h),
                None => RgbImage::from_pixel(w, h, image::Rgb([128, 128, 128])),
            };
            figures::draw_path(&mut tile, &gt_pts, 2.0, WHITE);
            if let Some((_, p)) = c.paths.iter().find(|(mm, _)| mm == m) {
                figures::draw_path(&mut tile, &path_points(p, c.plan_size, c.size), 2.0, RED);
            }
            figures::draw_endpoints(&mut tile, s[0], s[1], 3.0);
            row.push(tile);
        }
        row_labels.push(c.env.clone());
        rows.push(row);
    }
    let mut col_labels = vec!["IMAGE".to_string(), "GROUND TRUTH".to_string()];
    col_labels.extend(available.iter().map(|m| m.short().to_uppercase()));
    let grid = figures::Grid {
        rows,
        row_labels,
        col_labels,
        tile_w: 160,
        tile_h: 160,
        caption: "white: path on the ground truth; red: path on the method's costmap".into(),
    };
    let path = dir.join("qualitative.png");
    figures::save_png_atomic(&grid.render(), &path)?;
    Ok(path)
}

/// One environment's image with the ground-truth path and every method's path, and a legend.
fn paths_figure(c: &QualitativeCase, dir: &Path) -> Result<PathBuf> {
    let scale = 2u32;
    let (w, h) = c.size;
    let mut img = image::imageops::resize(
        &c.image,
        w * scale,
        h * scale,
        image::imageops::FilterType::Nearest,
    );
    let big = (w * scale, h * scale);
    for (m, p) in &c.paths {
        figures::draw_path(
            &mut img,
            &path_points(p, c.plan_size, big),
            3.0,
            method_color(*m),
        );
    }
    figures::draw_path(
        &mut img,
        &path_points(&c.gt_path, c.plan_size, big),
        3.0,
        WHITE,
    );
    let s = path_points(&[c.start, c.goal], c.plan_size, big);
    figures::draw_endpoints(&mut img, s[0], s[1], 5.0);
    let legend_h = 14 * (c.paths.len() as u32 + 1) + 8;
    let mut out = RgbImage::from_pixel(
        big.0.max(360),
        big.1 + legend_h,
        image::Rgb([255, 255, 255]),
    );
    image::imageops::replace(&mut out, &img, 0, 0);
    let mut y = big.1 + 4;
    figures::draw_text(
        &mut out,
        4,
        y,
        &format!("{} GROUND TRUTH (WHITE)", c.env),
        1,
        image::Rgb([0, 0, 0]),
    );
    for (m, _) in &c.paths {
        y += 14;
        figures::draw_disc(&mut out, 10.0, y as f32 + 3.5, 4.0, method_color(*m));
        figures::draw_text(&mut out, 20, y, m.short(), 1, image::Rgb([0, 0, 0]));
    }
    let path = dir.join(format!("paths_{}.png", c.env));
    figures::save_png_atomic(&out, &path)?;
    Ok(path)
}
