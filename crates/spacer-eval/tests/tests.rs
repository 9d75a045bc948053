//! Integration tests of spacer-eval: the `--quick` evaluation end to end, and determinism.

// The quick run on the real sets with whatever checkpoint exists.
mod quick;
