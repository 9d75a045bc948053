//! The loss-curve PNG of a training run, drawn with the `image` crate: log-scale losses against steps, train (raw and smoothed) and validation.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::log::LogRecord;
use crate::{Error, Result};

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
    let train: Vec<(f64, f64)> = log
        .iter()
        .filter(|r| r.kind == "train" && r.loss > 0.0)
        .map(|r| (r.step as f64, r.loss))
        .collect();
    let val: Vec<(f64, f64)> = log
        .iter()
        .filter(|r| r.kind == "val" && r.loss > 0.0)
        .map(|r| (r.step as f64, r.loss))
        .collect();
    let all = train.iter().chain(&val);
    let max_step = all.clone().map(|p| p.0).fold(1.0, f64::max);
    let lo = all.clone().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = all.map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() && hi.is_finite() {
        (
            lo.log10().floor(),
            hi.log10().ceil().max(lo.log10().floor() + 1.0),
        )
    } else {
        (-2.0, 0.0)
    };
    let pw = f64::from(W - LEFT - RIGHT);
    let ph = f64::from(H - TOP - BOTTOM);
    let to_px = |s: f64, l: f64| {
        (
            f64::from(LEFT) + s / max_step * pw,
            f64::from(TOP) + (hi - l.log10()) / (hi - lo) * ph,
        )
    };
    let grey = Rgb([210, 210, 210]);
    let black = Rgb([0, 0, 0]);
    let mut d = lo;
    while d <= hi + 1e-9 {
        let (_, y) = to_px(0.0, 10f64.powf(d));
        line(
            &mut img,
            (f64::from(LEFT), y),
            (f64::from(W - RIGHT), y),
            grey,
        );
        text(
            &mut img,
            8,
            y as i64 - 5,
            &format!("1e{}", d as i64),
            2,
            black,
        );
        d += 1.0;
    }
    for i in 0..=4 {
        let s = max_step * f64::from(i) / 4.0;
        let (x, _) = to_px(s, 10f64.powf(lo));
        line(
            &mut img,
            (x, f64::from(TOP)),
            (x, f64::from(H - BOTTOM)),
            grey,
        );
        text(
            &mut img,
            x as i64 - 10,
            i64::from(H - BOTTOM) + 10,
            &format!("{}", s.round() as i64),
            2,
            black,
        );
    }
    line(
        &mut img,
        (f64::from(LEFT), f64::from(H - BOTTOM)),
        (f64::from(W - RIGHT), f64::from(H - BOTTOM)),
        black,
    );
    line(
        &mut img,
        (f64::from(LEFT), f64::from(TOP)),
        (f64::from(LEFT), f64::from(H - BOTTOM)),
        black,
    );
    for w in train.windows(2) {
        line(
            &mut img,
            to_px(w[0].0, w[0].1),
            to_px(w[1].0, w[1].1),
            Rgb([190, 190, 190]),
        );
    }
    let mut ema: Option<f64> = None;
    let mut prev: Option<(f64, f64)> = None;
    for &(s, l) in &train {
        let e = match ema {
            Some(e) => 0.95 * e + 0.05 * l,
            None => l,
        };
        ema = Some(e);
        let p = to_px(s, e);
        if let Some(q) = prev {
            line(&mut img, q, p, Rgb([30, 80, 200]));
        }
        prev = Some(p);
    }
    for w in val.windows(2) {
        line(
            &mut img,
            to_px(w[0].0, w[0].1),
            to_px(w[1].0, w[1].1),
            Rgb([210, 40, 40]),
        );
    }
    for &(s, l) in &val {
        let (x, y) = to_px(s, l);
        for dy in -2..=2 {
            for dx in -2..=2 {
                put(&mut img, x as i64 + dx, y as i64 + dy, Rgb([210, 40, 40]));
            }
        }
    }
    let tmp = path.with_extension("tmp.png");
    img.save(&tmp).map_err(|source| Error::Image {
        path: tmp.clone(),
        source,
    })?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io("rename", path, e))
}
