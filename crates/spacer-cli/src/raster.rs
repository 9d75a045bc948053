//! `CostRaster`: a row-major grid of per-pixel costs, the one costmap type the tool passes around.

use crate::{Error, Result};

/// A costmap as a row-major grid of costs (`costs[y * width + x]`), lower = preferred.
///
/// Costs produced by SPACER lie in (0, 1); the nearest-patch method also gives [0, 1].
/// Non-finite values mean "unknown" to the exporters.
#[derive(Debug, Clone, PartialEq)]
pub struct CostRaster {
    /// Width in cells.
    pub width: u32,
    /// Height in cells.
    pub height: u32,
    /// Row-major costs, `width * height` of them.
    pub costs: Vec<f32>,
}

impl CostRaster {
    /// A raster, checking that `costs` holds exactly `width * height` values.
    pub fn new(width: u32, height: u32, costs: Vec<f32>) -> Result<Self> {
        let expected = width as usize * height as usize;
        if width == 0 || height == 0 {
            return Err(Error::invalid(
                "costmap",
                format!("is {width} x {height} cells; a costmap needs at least one cell"),
            ));
        }
        if costs.len() != expected {
            return Err(Error::invalid(
                "costmap",
                format!(
                    "holds {} values for {width} x {height} = {expected} cells",
                    costs.len()
                ),
            ));
        }
        Ok(Self {
            width,
            height,
            costs,
        })
    }

    /// The cost at `(x, y)`; `None` outside the grid.
    pub fn get(&self, x: u32, y: u32) -> Option<f32> {
        (x < self.width && y < self.height)
            .then(|| self.costs[y as usize * self.width as usize + x as usize])
    }

    /// Smallest and largest finite cost, `None` when no cost is finite.
    pub fn finite_range(&self) -> Option<(f32, f32)> {
        self.costs
            .iter()
            .copied()
            .filter(|c| c.is_finite())
            .fold(None, |acc, c| match acc {
                None => Some((c, c)),
                Some((lo, hi)) => Some((lo.min(c), hi.max(c))),
            })
    }

    /// Mean finite cost inside the rectangle `(x, y, width, height)` (clipped to the grid);
    /// `None` when it holds no finite cost.
    pub fn rect_mean(&self, x: u32, y: u32, width: u32, height: u32) -> Option<f32> {
        let x_end = x.saturating_add(width).min(self.width);
        let y_end = y.saturating_add(height).min(self.height);
        let mut sum = 0.0f64;
        let mut count = 0usize;
        for yy in y..y_end {
            for xx in x..x_end {
                let c = self.costs[yy as usize * self.width as usize + xx as usize];
                if c.is_finite() {
                    sum += f64::from(c);
                    count += 1;
                }
            }
        }
        (count > 0).then(|| (sum / count as f64) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_checks_length_and_size() {
        assert!(CostRaster::new(2, 2, vec![0.0; 4]).is_ok());
        assert!(CostRaster::new(2, 2, vec![0.0; 3]).is_err());
        assert!(CostRaster::new(0, 2, vec![]).is_err());
    }

    #[test]
    fn rect_mean_clips_and_skips_unknown() {
        let r = CostRaster::new(2, 2, vec![0.0, 1.0, f32::NAN, 0.5]).expect("raster");
        assert_eq!(r.rect_mean(0, 0, 10, 10), Some(0.5));
        assert_eq!(r.rect_mean(1, 0, 1, 1), Some(1.0));
        assert_eq!(r.rect_mean(0, 1, 1, 1), None);
        assert_eq!(r.finite_range(), Some((0.0, 1.0)));
    }
}
