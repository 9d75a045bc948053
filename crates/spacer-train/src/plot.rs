//! The loss-curve PNG of a training run, drawn with the `image` crate: log-scale losses against steps, train (raw and smoothed) and validation.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::log::LogRecord;
use crate::Result;

const W: u32 = 900;
const H: u32 = 520;
const LEFT: u32 = 70;
const RIGHT: u32 = 20;
const TOP: u32 = 20;
const BOTTOM: u32 = 50;

/// 3x5 pixel glyphs for axis labels (digits, '.', '-', 'e', 'k').
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        '-' => [0b000, 0b000, 0b111, 0b000, 0b000],
        'e' => [0b111, 0b101, 0b111, 0b100, 0b111],
        'k' => [0b100, 0b101, 0b110, 0b101, 0b101],
        _ => return None,
    })
}

fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, color: Rgb<u8>) {
    let mut cx = x;
    for c in s.chars() {
        if let Some(g) = glyph(c) {
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (0b100 >> col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                put(
                                    img,
                                    cx + col * scale + dx,
                                    y + row as i64 * scale + dy,
                                    color,
                                );
                            }
                        }
                    }
                }
            }
        }
        cx += 4 * scale;
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: Rgb<u8>) {
    let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        put(
            img,
            (x0 + t * (x1 - x0)).round() as i64,
            (y0 + t * (y1 - y0)).round() as i64,
            c,
        );
    }
}

/// Draws train loss (grey: every step, blue: exponential moving average) and validation loss
/// (red) on a log scale against the step; decades are grey horizontal lines labelled `1e-2`
/// etc., the x axis is labelled in steps.
pub fn write_loss_curve(log: &[LogRecord], path: &Path) -> Result<()> {
    let mut img = RgbImage::from_pixel(W, H, Rgb([255, 255, 255]));
    let points = |kind: &str| -> Vec<(f64, f64)> {
        log.iter()
            .filter(|r| r.kind == kind && r.loss > 0.0)
            .map(|r| (r.step as f64, r.loss))
            .collect()
    };
    let (train, val) = (points("train"), points("val"));
    let axes = Axes::fit(train.iter().chain(&val));
    draw_grid(&mut img, &axes);
    let px = |(s, l): (f64, f64)| axes.to_px(s, l);
    for w in train.windows(2) {
        line(&mut img, px(w[0]), px(w[1]), Rgb([190, 190, 190]));
    }
    let mut ema: Option<f64> = None;
    let mut prev: Option<(f64, f64)> = None;
    for &(s, l) in &train {
        let e = ema.map_or(l, |e| 0.95 * e + 0.05 * l);
        ema = Some(e);
        let p = axes.to_px(s, e);
        if let Some(q) = prev {
            line(&mut img, q, p, Rgb([30, 80, 200]));
        }
        prev = Some(p);
    }
    let red = Rgb([210, 40, 40]);
    for w in val.windows(2) {
        line(&mut img, px(w[0]), px(w[1]), red);
    }
    for &p in &val {
        let (x, y) = px(p);
        for dy in -2..=2 {
            for dx in -2..=2 {
                put(&mut img, x as i64 + dx, y as i64 + dy, red);
            }
        }
    }
    Ok(spacer_io::save_png_atomic(&img, path)?)
}

/// The plot's axes: steps from 0 to the last, losses on a log scale over whole decades.
struct Axes {
    max_step: f64,
    /// Lowest and highest decade (log10).
    lo: f64,
    hi: f64,
}

impl Axes {
    fn fit<'a>(points: impl Iterator<Item = &'a (f64, f64)> + Clone) -> Self {
        let max_step = points.clone().map(|p| p.0).fold(1.0, f64::max);
        let lo = points.clone().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let hi = points.map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) = if lo.is_finite() && hi.is_finite() {
            (
                lo.log10().floor(),
                hi.log10().ceil().max(lo.log10().floor() + 1.0),
            )
        } else {
            (-2.0, 0.0)
        };
        Self { max_step, lo, hi }
    }

    /// Pixel position of `(step, loss)`.
    fn to_px(&self, s: f64, l: f64) -> (f64, f64) {
        let pw = f64::from(W - LEFT - RIGHT);
        let ph = f64::from(H - TOP - BOTTOM);
        (
            f64::from(LEFT) + s / self.max_step * pw,
            f64::from(TOP) + (self.hi - l.log10()) / (self.hi - self.lo) * ph,
        )
    }
}

/// The decade and step grid lines with their labels, and the two axes.
fn draw_grid(img: &mut RgbImage, axes: &Axes) {
    let grey = Rgb([210, 210, 210]);
    let black = Rgb([0, 0, 0]);
    let mut d = axes.lo;
    while d <= axes.hi + 1e-9 {
        let (_, y) = axes.to_px(0.0, 10f64.powf(d));
        line(img, (f64::from(LEFT), y), (f64::from(W - RIGHT), y), grey);
        text(img, 8, y as i64 - 5, &format!("1e{}", d as i64), 2, black);
        d += 1.0;
    }
    for i in 0..=4 {
        let s = axes.max_step * f64::from(i) / 4.0;
        let (x, _) = axes.to_px(s, 10f64.powf(axes.lo));
        line(img, (x, f64::from(TOP)), (x, f64::from(H - BOTTOM)), grey);
        text(
            img,
            x as i64 - 10,
            i64::from(H - BOTTOM) + 10,
            &format!("{}", s.round() as i64),
            2,
            black,
        );
    }
    let (left, right) = (f64::from(LEFT), f64::from(W - RIGHT));
    let (top, bottom) = (f64::from(TOP), f64::from(H - BOTTOM));
    line(img, (left, bottom), (right, bottom), black);
    line(img, (left, top), (left, bottom), black);
}
