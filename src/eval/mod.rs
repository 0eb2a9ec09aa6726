//! Scoring predictions: the metrics (EPE, bad-N, D1) and the comparison of guidance modes
//! against the simplest alternatives (unguided, pasting the expanded hints, completing the
//! hints alone).
//!
//! - [`metrics`]: a disparity against ground truth;
//! - [`completion`]: the hints completed alone, no stereo (IP-Basic), the `complete` row;
//! - [`modes`]: one row per mode on one pair and hint set, split inside / outside the
//!   expanded region, and the paper-style table;
//! - [`mod@sparsification`]: whether a confidence map ranks pixels by their error.

pub mod completion;
pub mod metrics;
pub mod modes;
pub mod sparsification;

pub use completion::complete;
pub use metrics::{evaluate, Metrics};
pub use modes::{evaluate_modes, paste, table, EvalMode, ModeRecord};
pub use sparsification::{sparsification, Sparsification};
