//! Overlay images: a planned path drawn on the operator's image or on a colour rendering of the
//! costmap.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::{CostGrid, Error, Result};

const PATH_COLOUR: Rgb<u8> = Rgb([255, 40, 40]);
const START_COLOUR: Rgb<u8> = Rgb([40, 220, 40]);
const GOAL_COLOUR: Rgb<u8> = Rgb([40, 120, 255]);
const IMPASSABLE_COLOUR: Rgb<u8> = Rgb([90, 0, 90]);

/// The costmap in the project's colour ramp ([`crate::cost_colour`]), stretched from the
/// cheapest passable cost (dark blue) to the dearest (yellow-white); impassable cells purple.
pub fn render_costmap(grid: &CostGrid) -> RgbImage {
    let lo = grid.min_passable_cost().unwrap_or(0.0);
    let hi = grid.max_passable_cost().unwrap_or(1.0);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let w = grid.width();
    RgbImage::from_fn(grid.width() as u32, grid.height() as u32, |x, y| {
        let c = grid.costs()[y as usize * w + x as usize];
        if c.is_finite() {
            Rgb(crate::cost_colour((c - lo) / span))
        } else {
            IMPASSABLE_COLOUR
        }
    })
}

/// Draws `path` (grid cells) over `background` (any size: cells are scaled to it) or, when
/// `None`, over [`render_costmap`] enlarged by an integer factor to at least 512 pixels on the
/// long side (small maps stay legible). The line is about 1/200 of the image wide, with a green
/// start and a blue goal disc.
pub fn render_overlay(
    grid: &CostGrid,
    path: &[(usize, usize)],
    background: Option<&RgbImage>,
) -> RgbImage {
    let mut img = match background {
        Some(bg) => bg.clone(),
        None => {
            let map = render_costmap(grid);
            let long = grid.width().max(grid.height()) as u32;
            let factor = 512u32.div_ceil(long.max(1)).max(1);
            if factor > 1 {
                image::imageops::resize(
                    &map,
                    map.width() * factor,
                    map.height() * factor,
                    image::imageops::FilterType::Nearest,
                )
            } else {
                map
            }
        }
    };
    let sx = f64::from(img.width()) / grid.width() as f64;
    let sy = f64::from(img.height()) / grid.height() as f64;
    let to_px = |(x, y): (usize, usize)| ((x as f64 + 0.5) * sx, (y as f64 + 0.5) * sy);
    let radius = (f64::from(img.width().max(img.height())) / 400.0).max(0.5);
    for seg in path.windows(2) {
        let (a, b) = (to_px(seg[0]), to_px(seg[1]));
        let len = (b.0 - a.0).hypot(b.1 - a.1);
        let n = (len / (radius * 0.5).max(0.5)).ceil().max(1.0) as usize;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            disc(
                &mut img,
                a.0 + (b.0 - a.0) * t,
                a.1 + (b.1 - a.1) * t,
                radius,
                PATH_COLOUR,
            );
        }
    }
    if let (Some(&s), Some(&g)) = (path.first(), path.last()) {
        let (p, q) = (to_px(s), to_px(g));
        disc(&mut img, p.0, p.1, radius * 3.0, START_COLOUR);
        disc(&mut img, q.0, q.1, radius * 3.0, GOAL_COLOUR);
    }
    img
}

fn disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, colour: Rgb<u8>) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let (x0, x1) = ((cx - r).floor() as i64, (cx + r).ceil() as i64);
    let (y0, y1) = ((cy - r).floor() as i64, (cy + r).ceil() as i64);
    for y in y0.max(0)..=y1.min(h - 1) {
        for x in x0.max(0)..=x1.min(w - 1) {
            let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
            if dx * dx + dy * dy <= r * r + 0.25 {
                img.put_pixel(x as u32, y as u32, colour);
            }
        }
    }
}

/// Saves an RGB image as PNG atomically ([`spacer_io::save_png_atomic`]).
pub fn save_png_atomic(img: &RgbImage, path: &Path) -> Result<()> {
    Ok(spacer_io::save_png_atomic(img, path)?)
}

/// Renders `path` over the image at `image` (or over the costmap when `None`) and saves the
/// overlay PNG at `out` atomically.
pub fn save_overlay(
    grid: &CostGrid,
    path: &[(usize, usize)],
    image: Option<&Path>,
    out: &Path,
) -> Result<()> {
    let background = match image {
        Some(p) => Some(
            image::open(p)
                .map_err(|source| Error::Image {
                    path: p.to_path_buf(),
                    source,
                })?
                .to_rgb8(),
        ),
        None => None,
    };
    save_png_atomic(&render_overlay(grid, path, background.as_ref()), out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_draws_path_and_endpoints() {
        let grid = CostGrid::uniform(10, 10, 0.5, 1.0).expect("grid");
        let img = render_overlay(&grid, &[(0, 0), (9, 9)], None);
        assert_eq!(img.dimensions(), (520, 520));
        // Middle of the diagonal is path red; the start disc is green, the goal disc blue.
        assert_eq!(*img.get_pixel(260, 260), PATH_COLOUR);
        assert_eq!(*img.get_pixel(26, 26), START_COLOUR);
        assert_eq!(*img.get_pixel(494, 494), GOAL_COLOUR);
        // Off the path the costmap shows through (a uniform map is its cheapest colour).
        assert_eq!(*img.get_pixel(500, 20), Rgb(crate::cost_colour(0.0)));
        let bg = RgbImage::from_pixel(40, 20, Rgb([7, 7, 7]));
        let on_bg = render_overlay(&grid, &[(0, 5), (9, 5)], Some(&bg));
        assert_eq!(on_bg.dimensions(), (40, 20));
        assert_eq!(*on_bg.get_pixel(20, 11), PATH_COLOUR);
        assert_eq!(*on_bg.get_pixel(20, 2), Rgb([7, 7, 7]));
    }
}
