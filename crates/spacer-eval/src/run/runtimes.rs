//! The runtimes: each method's mean query time, the encoder's and the planner's, and a timed
//! pass for a run in which no other question timed the methods.

use std::time::Instant;

use super::shared::{rng_for, run_methods, Inputs, Timer};
use crate::clicks::ContextLength;
use crate::error::Result;
use crate::methods::MethodId;
use crate::records::{MethodRuntime, Runtimes};
use crate::settings::PreferenceSetting;

/// Runtimes alone: one timed query per image and method (the first ordering's Q1 setting, its
/// own seeds, nothing recorded), for a run in which no other question timed any.
pub(super) fn run_runtimes_alone(inputs: &Inputs<'_>, timer: &mut Timer) -> Result<()> {
    for (set, prepared) in inputs.sets {
        let setting = PreferenceSetting::q1(&set.preferences.primary_ordering());
        let costs = setting.class_costs(&set.legend, &inputs.bt)?;
        for p in prepared {
            let label = format!("runtimes/{}/{}", set.name, p.image.stem);
            run_methods(
                inputs.methods,
                p,
                &costs,
                ContextLength::Chain,
                &mut rng_for(inputs.cfg.seed, &label),
                inputs.available,
                timer,
            )?;
        }
    }
    Ok(())
}

/// The run's timings: each method's mean query time (the shared encoder's added to the
/// methods that use its latents), the encoder's, the planner's and the whole run's.
pub(super) fn runtimes_of(timer: &Timer, seg_training_s: f64, t_run: Instant) -> Runtimes {
    let threads = candle_core::utils::get_num_threads();
    let mean = |(s, n): (f64, usize)| if n > 0 { s / n as f64 } else { 0.0 };
    let encoder_mean_s = mean(timer.encoder);
    Runtimes {
        methods: timer
            .method
            .iter()
            .map(|(&m, &(s, n))| {
                let extra = match m {
                    MethodId::NearestPatch | MethodId::SegWeighted | MethodId::SegArgmax => {
                        encoder_mean_s
                    }
                    _ => 0.0,
                };
                MethodRuntime {
                    method: m,
                    mean_s: mean((s, n)) + extra,
                    n,
                }
            })
            .collect(),
        encoder_mean_s,
        planner_mean_s: mean(timer.planner),
        planner_n: timer.planner.1,
        seg_training_s,
        total_s: t_run.elapsed().as_secs_f64(),
        threads,
    }
}
