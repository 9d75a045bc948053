//! `Costmap`: a row-major grid of per-pixel costs, the one costmap type every crate passes
//! around (the models' output, the operator tool's exports and plans).

use crate::{Error, Result};

/// A costmap as a row-major grid of costs (`costs[y * width + x]`), lower = preferred.
///
/// It always has at least one cell and exactly `width * height` costs. Costs produced by the
/// models lie in [0, 1]; a non-finite cost means "unknown" to the operator tool's exporters.
#[derive(Debug, Clone, PartialEq)]
pub struct Costmap {
    width: u32,
    height: u32,
    costs: Vec<f32>,
}

impl Costmap {
    /// A costmap, checking that the grid has at least one cell and that `costs` holds exactly
    /// `width * height` values.
    pub fn new(width: u32, height: u32, costs: Vec<f32>) -> Result<Self> {
        let cells = width as usize * height as usize;
        if cells == 0 || costs.len() != cells {
            return Err(Error::CostmapSize {
                width,
                height,
                len: costs.len(),
            });
        }
        Ok(Self {
            width,
            height,
            costs,
        })
    }

    /// Width in cells.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in cells.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The costs, row-major (`y * width + x`).
    pub fn costs(&self) -> &[f32] {
        &self.costs
    }

    /// The costs, row-major, without the grid.
    pub fn into_costs(self) -> Vec<f32> {
        self.costs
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
        assert!(Costmap::new(2, 2, vec![0.0; 4]).is_ok());
        let short = Costmap::new(2, 2, vec![0.0; 3]).expect_err("too few costs");
        assert_eq!(
            short.to_string(),
            "costmap: holds 3 values for 2 x 2 = 4 cells"
        );
        let empty = Costmap::new(0, 2, vec![]).expect_err("no cells");
        assert_eq!(
            empty.to_string(),
            "costmap: is 0 x 2 cells; a costmap needs at least one cell"
        );
    }

    #[test]
    fn get_is_row_major_and_none_outside() {
        let c = Costmap::new(3, 2, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]).expect("costmap");
        assert_eq!((c.width(), c.height()), (3, 2));
        assert_eq!(c.get(2, 1), Some(5.0));
        assert_eq!(c.get(1, 0), Some(1.0));
        assert_eq!(c.get(3, 0), None);
        assert_eq!(c.get(0, 2), None);
        assert_eq!(c.into_costs().len(), 6);
    }

    #[test]
    fn rect_mean_clips_and_skips_unknown() {
        let c = Costmap::new(2, 2, vec![0.0, 1.0, f32::NAN, 0.5]).expect("costmap");
        assert_eq!(c.rect_mean(0, 0, 10, 10), Some(0.5));
        assert_eq!(c.rect_mean(1, 0, 1, 1), Some(1.0));
        assert_eq!(c.rect_mean(0, 1, 1, 1), None);
        assert_eq!(c.finite_range(), Some((0.0, 1.0)));
    }
}
