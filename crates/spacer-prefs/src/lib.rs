//! Scaled preferences, preference contexts and the Bradley-Terry model that links them to costs.
//!
//! A [`ScaledPreference`] says that one terrain [`Patch`] is preferred (cheaper) to another with a
//! strength in [0, 1]; a [`PreferenceContext`] is an ordered list of them, stored as versioned
//! JSON (see `docs/PREFERENCES.md`). [`BradleyTerry`] maps strengths to cost gaps and back.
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
