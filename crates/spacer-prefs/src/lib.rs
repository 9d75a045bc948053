//! Scaled preferences, preference contexts and the Bradley-Terry model that links them to costs.
//!
//! A [`ScaledPreference`] says that one terrain [`Patch`] is preferred (cheaper) to another with a
//! strength in [0, 1]; a [`PreferenceContext`] is an ordered list of them, stored as versioned
//! JSON (see `docs/PREFERENCES.md`). [`BradleyTerry`] maps strengths to cost gaps and back.
//!
//! # Examples
//!
//! Road (terrain 0) is strongly preferred to grass (1), grass mildly to sand (2); the
//! context-level inverse gives costs whose gaps reproduce both strengths.
//!
//! ```
//! use spacer_prefs::{BradleyTerry, InferenceConfig, Patch, PreferenceContext, ScaledPreference};
//!
//! let pair = |a: u32, b: u32, strength: f32| {
//!     ScaledPreference::new(Patch::rect(0, 0, 16, 16), Patch::rect(16, 0, 16, 16), strength)
//!         .with_terrains(a, b)
//! };
//! let context = PreferenceContext::new(vec![pair(0, 1, 0.8), pair(1, 2, 0.3)])?;
//! let bt = BradleyTerry::new(5.0)?;
//! let estimate = context.infer_costs(&bt, &InferenceConfig::default())?;
//! let cost = |t: u32| {
//!     let i = estimate.terrains.iter().position(|&u| u == t).expect("terrain");
//!     estimate.costs[i] as f32
//! };
//! assert!(cost(0) < cost(1) && cost(1) < cost(2));
//! assert!((bt.strength_from_gap(cost(1) - cost(0)) - 0.8).abs() < 1e-3);
//! assert!((bt.strength_from_gap(cost(2) - cost(1)) - 0.3).abs() < 1e-3);
//! # Ok::<(), spacer_prefs::Error>(())
//! ```
#![deny(missing_docs)]

mod bradley_terry;
mod context;
mod error;
mod inverse;
mod patch;

pub use bradley_terry::{BradleyTerry, MAX_STRENGTH, PAPER_BETA};
pub use context::{PreferenceContext, ScaledPreference, CONTEXT_FORMAT_VERSION, MAX_CONTEXT_PAIRS};
pub use error::{Error, Result};
pub use inverse::{
    infer_costs, CostEstimate, InferenceConfig, InferenceMethod, OrderingCycle, PairResidual,
    PairWeighting,
};
pub use patch::Patch;
