//! The one colour ramp every costmap picture of the project is drawn with: the CLI's and the
//! server's costmaps, the evaluation's figures and the planner's overlays.

/// Control points of the ramp (cost 0 = dark blue, preferred; cost 1 = yellow-white, avoided),
/// perceptually ordered in the spirit of matplotlib's "inferno": brightness rises with cost, so
/// the picture reads the same in grey.
const RAMP: [(f32, [u8; 3]); 6] = [
    (0.0, [12, 7, 60]),
    (0.2, [72, 12, 110]),
    (0.4, [140, 38, 105]),
    (0.6, [212, 72, 66]),
    (0.8, [248, 150, 20]),
    (1.0, [252, 250, 164]),
];

/// The colour of an unknown (non-finite) cost.
pub const UNKNOWN_COLOUR: [u8; 3] = [128, 128, 128];

/// The ramp colour of `cost` (clamped to [0, 1]; non-finite costs are [`UNKNOWN_COLOUR`]).
///
/// # Examples
///
/// ```
/// let cheap = spacer_plan::cost_colour(0.0);
/// let dear = spacer_plan::cost_colour(1.0);
/// assert!(cheap.iter().map(|&c| u32::from(c)).sum::<u32>() < dear.iter().map(|&c| u32::from(c)).sum());
/// assert_eq!(spacer_plan::cost_colour(f32::NAN), spacer_plan::UNKNOWN_COLOUR);
/// ```
pub fn cost_colour(cost: f32) -> [u8; 3] {
    if !cost.is_finite() {
        return UNKNOWN_COLOUR;
    }
    let c = cost.clamp(0.0, 1.0);
    for pair in RAMP.windows(2) {
        let ((c0, a), (c1, b)) = (pair[0], pair[1]);
        if c <= c1 {
            let t = (c - c0) / (c1 - c0);
            let mix = |i: usize| {
                (f32::from(a[i]) + t * (f32::from(b[i]) - f32::from(a[i]))).round() as u8
            };
            return [mix(0), mix(1), mix(2)];
        }
    }
    RAMP[RAMP.len() - 1].1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ramp_brightens_with_cost() {
        let lum =
            |c: [u8; 3]| 0.3 * f32::from(c[0]) + 0.59 * f32::from(c[1]) + 0.11 * f32::from(c[2]);
        let mut last = -1.0;
        for i in 0..=20 {
            let l = lum(cost_colour(i as f32 / 20.0));
            assert!(l > last, "step {i}");
            last = l;
        }
        assert_eq!(cost_colour(f32::NAN), UNKNOWN_COLOUR);
        assert_eq!(cost_colour(-3.0), cost_colour(0.0));
    }
}
