//! Integration tests of the `spacer` operator tool: exports, the shipped example, the command
//! line, the HTTP API in-process and the page end to end in headless Chromium.

// Shared helpers: model weights, test servers, HTTP calls.
mod support;

// Export files read back (PGM + YAML, Nav2, 16-bit PNG, npy).
mod exports;

// The shipped example is what `spacer make-example` makes.
mod example;

// The `spacer` binary: costmap, plan and bad input.
mod cli;

// The HTTP API in-process: the happy path, elicitation, and bad input.
mod http_api;

// Each image's encoding kept by the server: reused on a changed context, dropped with its image.
mod prepared;

// The page in headless Chromium through chromedriver.
mod browser;

// Hostile clients: stalled uploads, huge heads, job floods, other sites, damaged images.
mod hostile;

// Every reader of operator input fed arbitrary bytes (proptest).
mod readers;

// A server process under all of those at once, its peak memory bounded.
mod soak;
