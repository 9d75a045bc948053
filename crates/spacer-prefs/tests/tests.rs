//! Integration tests of spacer-prefs, one module per area.

// Shared proptest strategies and the deterministic runner config.
mod strategies;

// The JSON format: round trips, every validation error, atomic save.
mod json;

// Never a panic: arbitrary bytes and arbitrary JSON values fed to the loader.
mod fuzz;

// Laws of the Bradley-Terry model and of the context-level inverse.
mod laws;

// The context-level inverse on hand-made graphs: components, cycles, residuals, unit mapping.
mod inverse;

// Cross-check of the inverse against choix (committed vectors).
mod choix;
