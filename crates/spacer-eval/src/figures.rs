//! Figures drawn with the `image` crate: a colour map for costmaps, paths, a small bitmap font
//! for labels, and labelled grids of tiles.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::error::{Error, Result};

/// The colour of a cost in [0, 1] (clamped; `NaN` is grey): the project's one ramp,
/// [`spacer_plan::cost_colour`].
pub(crate) fn cost_color(v: f32) -> Rgb<u8> {
    Rgb(spacer_plan::cost_colour(v))
}

/// A costmap as a colour image.
pub(crate) fn costmap_image(costs: &[f32], w: u32, h: u32) -> RgbImage {
    assert_eq!(costs.len(), (w * h) as usize, "costmap size mismatch");
    RgbImage::from_fn(w, h, |x, y| cost_color(costs[(y * w + x) as usize]))
}

/// Draws a filled disc.
pub(crate) fn draw_disc(img: &mut RgbImage, cx: f32, cy: f32, r: f32, color: Rgb<u8>) {
    let (w, h) = img.dimensions();
    let x0 = (cx - r).floor().max(0.0) as u32;
    let y0 = (cy - r).floor().max(0.0) as u32;
    let x1 = ((cx + r).ceil() as u32).min(w.saturating_sub(1));
    let y1 = ((cy + r).ceil() as u32).min(h.saturating_sub(1));
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            if dx * dx + dy * dy <= r * r {
                img.put_pixel(x, y, color);
            }
        }
    }
}

/// Draws a polyline through points given in pixel coordinates, `thickness` pixels wide.
pub(crate) fn draw_path(img: &mut RgbImage, points: &[(f32, f32)], thickness: f32, color: Rgb<u8>) {
    let r = (thickness * 0.5).max(0.5);
    for pair in points.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let steps = (len / (r * 0.5)).ceil().max(1.0) as usize;
        for s in 0..=steps {
            let t = s as f32 / steps as f32;
            draw_disc(img, a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, r, color);
        }
    }
    if points.len() == 1 {
        draw_disc(img, points[0].0, points[0].1, r, color);
    }
}

/// Start (green) and goal (red) markers with a white rim.
pub(crate) fn draw_endpoints(img: &mut RgbImage, start: (f32, f32), goal: (f32, f32), r: f32) {
    for (p, c) in [(start, Rgb([0, 200, 0])), (goal, Rgb([230, 0, 0]))] {
        draw_disc(img, p.0, p.1, r + 1.5, Rgb([255, 255, 255]));
        draw_disc(img, p.0, p.1, r, c);
    }
}

/// 5x7 glyphs, one byte per row (bit 4 = leftmost column).
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '/' => [0x01, 0x02, 0x02, 0x04, 0x08, 0x08, 0x10],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '*' => [0, 0x04, 0x15, 0x0E, 0x15, 0x04, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        _ => [0; 7],
    }
}

/// Width in pixels of `text` drawn at `scale`.
pub(crate) fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * 6 * scale
}

/// Draws `text` with its top-left corner at `(x, y)`, each font pixel `scale` pixels wide.
pub(crate) fn draw_text(
    img: &mut RgbImage,
    x: u32,
    y: u32,
    text: &str,
    scale: u32,
    color: Rgb<u8>,
) {
    let (w, h) = img.dimensions();
    for (i, c) in text.chars().enumerate() {
        let g = glyph(c);
        let gx = x + i as u32 * 6 * scale;
        for (row, bits) in g.iter().enumerate() {
            for col in 0..5u32 {
                if bits & (0x10 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let (px, py) = (gx + col * scale + dx, y + row as u32 * scale + dy);
                            if px < w && py < h {
                                img.put_pixel(px, py, color);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// A grid of equally sized tiles with row labels on the left and column labels on top.
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    /// Rows of tiles (each resized to `tile_w x tile_h`, nearest neighbour).
    pub rows: Vec<Vec<RgbImage>>,
    /// One label per row.
    pub row_labels: Vec<String>,
    /// One label per column.
    pub col_labels: Vec<String>,
    /// Width of a tile in the figure.
    pub tile_w: u32,
    /// Height of a tile in the figure.
    pub tile_h: u32,
    /// A caption line drawn at the bottom.
    pub caption: String,
}

impl Grid {
    /// Renders the grid on a white background.
    pub(crate) fn render(&self) -> RgbImage {
        let scale = 2;
        let pad = 6;
        let label_w = self
            .row_labels
            .iter()
            .map(|l| text_width(l, scale))
            .max()
            .unwrap_or(0)
            + 2 * pad;
        let header_h = 7 * scale + 2 * pad;
        let caption_h = if self.caption.is_empty() {
            0
        } else {
            7 * scale + 2 * pad
        };
        let n_cols = self.rows.iter().map(|r| r.len()).max().unwrap_or(0) as u32;
        let n_rows = self.rows.len() as u32;
        let width = label_w + n_cols * (self.tile_w + pad) + pad;
        let height = header_h + n_rows * (self.tile_h + pad) + caption_h + pad;
        let width = width.max(text_width(&self.caption, scale) + 2 * pad);
        let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
        let black = Rgb([0, 0, 0]);
        for (j, l) in self.col_labels.iter().enumerate() {
            let x0 = label_w + j as u32 * (self.tile_w + pad);
            let tw = text_width(l, scale);
            let x = x0 + self.tile_w.saturating_sub(tw) / 2;
            draw_text(&mut img, x, pad, l, scale, black);
        }
        for (i, row) in self.rows.iter().enumerate() {
            let y0 = header_h + i as u32 * (self.tile_h + pad);
            if let Some(l) = self.row_labels.get(i) {
                let y = y0 + self.tile_h.saturating_sub(7 * scale) / 2;
                draw_text(&mut img, pad, y, l, scale, black);
            }
            for (j, tile) in row.iter().enumerate() {
                let x0 = label_w + j as u32 * (self.tile_w + pad);
                let t = image::imageops::resize(
                    tile,
                    self.tile_w,
                    self.tile_h,
                    image::imageops::FilterType::Nearest,
                );
                image::imageops::replace(&mut img, &t, x0 as i64, y0 as i64);
            }
        }
        if !self.caption.is_empty() {
            let y = header_h + n_rows * (self.tile_h + pad) + pad;
            draw_text(&mut img, pad, y, &self.caption, scale, black);
        }
        img
    }
}

/// Writes a PNG atomically ([`spacer_io::save_png_atomic`]), creating the folder first.
pub(crate) fn save_png_atomic(img: &RgbImage, path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    Ok(spacer_io::save_png_atomic(img, path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colormap_ends_and_nan() {
        assert_eq!(cost_color(0.0), Rgb([12, 7, 60]));
        assert_eq!(cost_color(1.0), Rgb([252, 250, 164]));
        assert_eq!(cost_color(f32::NAN), Rgb([128, 128, 128]));
        assert_eq!(cost_color(-3.0), cost_color(0.0));
    }

    #[test]
    fn text_marks_pixels_and_grid_has_expected_size() {
        let mut img = RgbImage::new(40, 10);
        draw_text(&mut img, 0, 0, "E1", 1, Rgb([255, 255, 255]));
        assert!(img.pixels().any(|p| p.0[0] == 255));
        let g = Grid {
            rows: vec![vec![RgbImage::new(4, 4); 3]; 2],
            row_labels: vec!["P1".into(), "P2".into()],
            col_labels: vec!["A".into(), "B".into(), "C".into()],
            tile_w: 32,
            tile_h: 32,
            caption: String::new(),
        };
        let r = g.render();
        assert!(r.width() > 3 * 32 && r.height() > 2 * 32);
    }

    #[test]
    fn path_drawn_between_points() {
        let mut img = RgbImage::new(20, 20);
        draw_path(
            &mut img,
            &[(2.0, 10.0), (18.0, 10.0)],
            2.0,
            Rgb([255, 0, 0]),
        );
        assert_eq!(img.get_pixel(10, 10).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(10, 2).0, [0, 0, 0]);
    }
}
