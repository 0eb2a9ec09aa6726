//! CPU kernels behind the network, in the `gemm` crate's layout: [`cpu`] is the one place
//! that decides which instruction set runs; each kernel has a portable path and the SIMD
//! paths this CPU may take, all tested against each other on the machine that runs the
//! tests.
//!
//! - [`batch_norm`]: training BatchNorm (batch statistics) and its backward in fused passes,
//!   a backend extension like the convolutions;
//! - [`conv3d`]: 3-D (and 2-D) convolutions, forward and backward, with the BatchNorm,
//!   residual and ReLU fused at inference, plugged into burn as a backend extension;
//! - [`expansion`]: the SIMD lanes of sparsity expansion (padded colour planes, 64-pixel
//!   colour masks, cell keys in registers, row merges).

pub(crate) mod batch_norm;
pub(crate) mod conv3d;
pub(crate) mod cpu;
pub(crate) mod expansion;
