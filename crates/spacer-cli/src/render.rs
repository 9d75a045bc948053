//! Pictures for people: a colour costmap, and the terrain image with the costmap and a planned
//! path drawn over it.

use image::{Rgb, RgbImage, Rgba, RgbaImage};

use spacer_model::Costmap;

/// The ramp colour of `cost` (clamped to [0, 1]): the project's one ramp,
/// [`spacer_plan::cost_colour`].
pub(crate) fn cost_color(cost: f32) -> [u8; 3] {
    spacer_plan::cost_colour(cost)
}

/// The costmap as an RGBA picture (opaque), one pixel per cell.
pub(crate) fn colorize(raster: &Costmap) -> RgbaImage {
    RgbaImage::from_fn(raster.width(), raster.height(), |x, y| {
        let [r, g, b] = cost_color(raster.get(x, y).unwrap_or(f32::NAN));
        Rgba([r, g, b, 255])
    })
}

/// What to draw over the terrain image.
#[derive(Debug, Clone)]
pub struct OverlayConfig {
    /// Opacity of the costmap over the image, in [0, 1].
    pub costmap_alpha: f32,
    /// Line width of the path, in image pixels.
    pub path_width_px: f32,
    /// Colour of the path.
    pub path_color: [u8; 3],
}

impl Default for OverlayConfig {
    fn default() -> Self {
        Self {
            costmap_alpha: 0.55,
            path_width_px: 3.0,
            path_color: [0, 255, 140],
        }
    }
}

/// The image with the costmap blended over it (scaled to the image's size, nearest cell).
pub(crate) fn blend_costmap(image: &RgbImage, raster: &Costmap, alpha: f32) -> RgbImage {
    let alpha = alpha.clamp(0.0, 1.0);
    let (w, h) = image.dimensions();
    RgbImage::from_fn(w, h, |x, y| {
        let cx = (u64::from(x) * u64::from(raster.width()) / u64::from(w.max(1))) as u32;
        let cy = (u64::from(y) * u64::from(raster.height()) / u64::from(h.max(1))) as u32;
        let c = cost_color(raster.get(cx, cy).unwrap_or(f32::NAN));
        let p = image.get_pixel(x, y).0;
        let mix =
            |i: usize| (f32::from(p[i]) * (1.0 - alpha) + f32::from(c[i]) * alpha).round() as u8;
        Rgb([mix(0), mix(1), mix(2)])
    })
}

/// Paints a filled disc of radius `r` (pixels) at `(cx, cy)`.
pub(crate) fn fill_disc(img: &mut RgbImage, cx: f32, cy: f32, r: f32, color: [u8; 3]) {
    let (w, h) = img.dimensions();
    let x0 = (cx - r).floor().max(0.0) as u32;
    let y0 = (cy - r).floor().max(0.0) as u32;
    let x1 = ((cx + r).ceil().max(0.0) as u32).min(w.saturating_sub(1));
    let y1 = ((cy + r).ceil().max(0.0) as u32).min(h.saturating_sub(1));
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            if dx * dx + dy * dy <= r * r && x < w && y < h {
                img.put_pixel(x, y, Rgb(color));
            }
        }
    }
}

/// Draws a polyline through `points` (image pixel coordinates) of the given width.
pub(crate) fn draw_polyline(
    img: &mut RgbImage,
    points: &[(f32, f32)],
    width_px: f32,
    color: [u8; 3],
) {
    let r = (width_px / 2.0).max(0.5);
    if let [only] = points {
        fill_disc(img, only.0, only.1, r, color);
    }
    for seg in points.windows(2) {
        let ((x0, y0), (x1, y1)) = (seg[0], seg[1]);
        let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
        let steps = (len / (r * 0.5).max(0.5)).ceil().max(1.0) as usize;
        for i in 0..=steps {
            let t = i as f32 / steps as f32;
            fill_disc(img, x0 + t * (x1 - x0), y0 + t * (y1 - y0), r, color);
        }
    }
}

/// The terrain image with the costmap blended over it, the path (image pixel coordinates)
/// drawn with a dark outline, a green start disc and a red goal disc.
pub fn render_overlay(
    image: &RgbImage,
    raster: &Costmap,
    path_px: Option<&[(f32, f32)]>,
    start_goal_px: Option<((f32, f32), (f32, f32))>,
    cfg: &OverlayConfig,
) -> RgbImage {
    let mut out = blend_costmap(image, raster, cfg.costmap_alpha);
    if let Some(path) = path_px {
        draw_polyline(&mut out, path, cfg.path_width_px + 2.0, [0, 0, 0]);
        draw_polyline(&mut out, path, cfg.path_width_px, cfg.path_color);
    }
    if let Some((s, g)) = start_goal_px {
        let r = cfg.path_width_px + 3.0;
        fill_disc(&mut out, s.0, s.1, r + 1.5, [0, 0, 0]);
        fill_disc(&mut out, s.0, s.1, r, [40, 220, 60]);
        fill_disc(&mut out, g.0, g.1, r + 1.5, [0, 0, 0]);
        fill_disc(&mut out, g.0, g.1, r, [235, 40, 40]);
    }
    out
}

/// Encodes an RGB image as PNG bytes.
pub fn png_bytes_rgb(img: &RgbImage) -> crate::Result<Vec<u8>> {
    encode(
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::Rgb8,
    )
}

/// Encodes an RGBA image as PNG bytes.
pub(crate) fn png_bytes_rgba(img: &RgbaImage) -> crate::Result<Vec<u8>> {
    encode(
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::Rgba8,
    )
}

fn encode(raw: &[u8], w: u32, h: u32, color: image::ExtendedColorType) -> crate::Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(raw, w, h, color)
        .map_err(|source| crate::Error::Image {
            what: "encoding PNG".to_owned(),
            source,
        })?;
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_draws_the_path() {
        let img = RgbImage::from_pixel(20, 20, Rgb([0, 0, 0]));
        let raster = Costmap::new(10, 10, vec![0.0; 100]).expect("raster");
        let cfg = OverlayConfig::default();
        let out = render_overlay(
            &img,
            &raster,
            Some(&[(2.0, 10.0), (18.0, 10.0)]),
            None,
            &cfg,
        );
        assert_eq!(out.get_pixel(10, 10).0, cfg.path_color);
        assert_ne!(out.get_pixel(10, 2).0, cfg.path_color);
    }
}
