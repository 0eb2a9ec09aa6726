//! Integration tests (one binary to keep link time down on 2 cores):
//! - `parity`: against outputs of the official PyTorch code (`tests/fixtures/`);
//! - `inputs`: bad input gives clear errors, through the library and the CLI;
//! - `outputs`: `infer --calib --ply` against points computed by hand, sharded and resumed
//!   directory jobs;
//! - `rectify`: rectification against OpenCV's values, calibration formats, the alignment
//!   check, `rectify` and `infer --rectify`;
//! - `band`: the disparity search band against every level, its widening, hints with
//!   outliers, `infer --disp-range` and the band in `--json`;
//! - `fuzz`: bounded mutation fuzzing of every parser of outside data;
//! - `wgpu` (feature `wgpu`): burn-wgpu gives the disparities of burn-flex.

mod common;

/// Counts each thread's allocations (`common::peak_bytes_of`) for the fuzz tests' memory bound.
#[global_allocator]
static ALLOC: common::CountingAlloc = common::CountingAlloc;

mod band;
mod fuzz;
mod gradients;
mod guidance;
mod inputs;
mod outputs;
mod parity;
mod rectify;
mod tiling;
mod training;
mod weights;
#[cfg(feature = "wgpu")]
mod wgpu;
