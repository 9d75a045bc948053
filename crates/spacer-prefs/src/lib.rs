//! Scaled preferences, preference contexts and the Bradley-Terry model that links them to costs.
#![deny(missing_docs)]
