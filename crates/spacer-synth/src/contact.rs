//! The contact sheet: the first samples of a dataset in one PNG for a person to look at.
//!
//! One row per sample: the image with each context patch outlined in its region's colour, the
//! costmap (black = 0, white = 1), the labels in a fixed palette, then one column per pair: the
//! preferred patch above the other patch, each framed in its region's colour, and below them a
//! bar whose filled length is the strength (full width = 1).

use image::{imageops, Rgb, RgbImage};
use spacer_prefs::Patch;

use crate::dataset::{Dataset, Sample};
use crate::Result;

const PALETTE: [[u8; 3]; 8] = [
    [230, 25, 75],
    [60, 180, 75],
    [255, 225, 25],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
];

const GAP: u32 = 4;
const PATCH_VIEW: u32 = 40;
const BAR_H: u32 = 6;

fn label_colour(label: u32) -> Rgb<u8> {
    Rgb(PALETTE[label as usize % PALETTE.len()])
}

fn outline(img: &mut RgbImage, x: u32, y: u32, w: u32, h: u32, colour: Rgb<u8>) {
    let (iw, ih) = img.dimensions();
    for dx in 0..w {
        for yy in [y, y + h.saturating_sub(1)] {
            if x + dx < iw && yy < ih {
                img.put_pixel(x + dx, yy, colour);
            }
        }
    }
    for dy in 0..h {
        for xx in [x, x + w.saturating_sub(1)] {
            if xx < iw && y + dy < ih {
                img.put_pixel(xx, y + dy, colour);
            }
        }
    }
}

fn patch_image(sample: &Sample, patch: &Patch) -> RgbImage {
    match patch {
        Patch::Rect {
            x,
            y,
            width,
            height,
        } => imageops::crop_imm(&sample.image, *x, *y, *width, *height).to_image(),
        Patch::File { path } => image::open(path)
            .map(|i| i.to_rgb8())
            .unwrap_or_else(|_| RgbImage::from_pixel(8, 8, Rgb([255, 0, 255]))),
    }
}

fn row(sample: &Sample, max_pairs: usize) -> RgbImage {
    let (w, h) = sample.size;
    let pair_w = PATCH_VIEW + GAP;
    let row_h = h.max(2 * PATCH_VIEW + BAR_H + 3 * GAP);
    let width = 3 * (w + GAP) + max_pairs as u32 * pair_w;
    let mut out = RgbImage::from_pixel(width, row_h, Rgb([32, 32, 32]));
    let mut marked = sample.image.clone();
    for pair in &sample.context.pairs {
        for (patch, terrain) in [
            (&pair.preferred, pair.preferred_terrain),
            (&pair.other, pair.other_terrain),
        ] {
            if let Patch::Rect {
                x,
                y,
                width,
                height,
            } = patch
            {
                outline(
                    &mut marked,
                    *x,
                    *y,
                    *width,
                    *height,
                    label_colour(terrain.unwrap_or(0)),
                );
            }
        }
    }
    imageops::replace(&mut out, &marked, 0, 0);
    let cost = RgbImage::from_fn(w, h, |x, y| {
        let c = sample.costmap[(y * w + x) as usize];
        let v = (c.clamp(0.0, 1.0) * 255.0).round() as u8;
        Rgb([v, v, v])
    });
    imageops::replace(&mut out, &cost, i64::from(w + GAP), 0);
    let labels = RgbImage::from_fn(w, h, |x, y| {
        label_colour(u32::from(sample.labels[(y * w + x) as usize]))
    });
    imageops::replace(&mut out, &labels, i64::from(2 * (w + GAP)), 0);
    for (p, pair) in sample.context.pairs.iter().take(max_pairs).enumerate() {
        let x0 = 3 * (w + GAP) + p as u32 * pair_w;
        for (slot, (patch, terrain)) in [
            (&pair.preferred, pair.preferred_terrain),
            (&pair.other, pair.other_terrain),
        ]
        .into_iter()
        .enumerate()
        {
            let view = imageops::resize(
                &patch_image(sample, patch),
                PATCH_VIEW - 4,
                PATCH_VIEW - 4,
                imageops::FilterType::Nearest,
            );
            let y0 = slot as u32 * (PATCH_VIEW + GAP);
            let colour = label_colour(terrain.unwrap_or(0));
            for t in 0..2 {
                outline(
                    &mut out,
                    x0 + t,
                    y0 + t,
                    PATCH_VIEW - 2 * t,
                    PATCH_VIEW - 2 * t,
                    colour,
                );
            }
            imageops::replace(&mut out, &view, i64::from(x0 + 2), i64::from(y0 + 2));
        }
        let bar_y = 2 * (PATCH_VIEW + GAP);
        let filled = (pair.strength.clamp(0.0, 1.0) * PATCH_VIEW as f32).round() as u32;
        for x in 0..PATCH_VIEW {
            for y in 0..BAR_H {
                let c = if x < filled {
                    Rgb([80, 220, 120])
                } else {
                    Rgb([90, 90, 90])
                };
                out.put_pixel(x0 + x, bar_y + y, c);
            }
        }
    }
    out
}

/// A contact sheet of the first `n` samples of `dataset` (see the module docs for the layout).
pub fn contact_sheet(dataset: &Dataset, n: usize) -> Result<RgbImage> {
    let samples = (0..n.min(dataset.len()))
        .map(|i| dataset.get(i))
        .collect::<Result<Vec<_>>>()?;
    let max_pairs = samples
        .iter()
        .map(|s| s.context.len())
        .max()
        .unwrap_or(0)
        .max(1);
    let rows: Vec<RgbImage> = samples.iter().map(|s| row(s, max_pairs)).collect();
    let width = rows.iter().map(|r| r.width()).max().unwrap_or(1);
    let height: u32 = rows.iter().map(|r| r.height() + GAP).sum::<u32>().max(1);
    let mut sheet = RgbImage::from_pixel(width, height, Rgb([16, 16, 16]));
    let mut y = 0;
    for r in &rows {
        imageops::replace(&mut sheet, r, 0, i64::from(y));
        y += r.height() + GAP;
    }
    Ok(sheet)
}
