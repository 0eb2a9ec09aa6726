//! Integration tests (one binary to keep link time down on 2 cores):
//! - `parity`: against outputs of the official PyTorch code (`tests/fixtures/`);
//! - `inputs`: bad input gives clear errors, through the library and the CLI.

mod common;
mod gradients;
mod guidance;
mod inputs;
mod parity;
mod training;
mod weights;
