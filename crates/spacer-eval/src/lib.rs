//! The paper's experiments on real labelled maps: baselines, tables and figures.
#![deny(missing_docs)]
