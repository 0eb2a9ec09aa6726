//! Choosing the compute backend at run time (burn 0.22 dispatches on the device).

use crate::error::{Error, Result};
use burn::prelude::Device;

/// A backend the user can ask for (`--device`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// burn-flex: pure-Rust CPU backend (gemm + SIMD + rayon); the default.
    #[default]
    Flex,
    /// burn-ndarray: the older CPU backend (cargo feature `ndarray`); 10-300x slower on 3-D convs.
    Ndarray,
    /// burn-wgpu on the default GPU adapter (cargo feature `wgpu`).
    Wgpu,
}

impl std::str::FromStr for Backend {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "flex" | "cpu" => Ok(Self::Flex),
            "ndarray" => Ok(Self::Ndarray),
            "wgpu" | "gpu" => Ok(Self::Wgpu),
            other => Err(Error::invalid(
                "device",
                format!("'{other}' (expected flex, ndarray or wgpu)"),
            )),
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Flex => "flex",
            Self::Ndarray => "ndarray",
            Self::Wgpu => "wgpu",
        })
    }
}

impl Backend {
    /// The burn device for this backend, or an error saying which cargo feature is missing.
    pub fn device(self) -> Result<Device> {
        match self {
            Self::Flex => Ok(Device::flex()),
            #[cfg(feature = "ndarray")]
            #[allow(deprecated)]
            Self::Ndarray => Ok(Device::ndarray()),
            #[cfg(not(feature = "ndarray"))]
            Self::Ndarray => Err(Error::invalid(
                "device",
                "ndarray is not compiled in; rebuild with `--features ndarray`",
            )),
            #[cfg(feature = "wgpu")]
            Self::Wgpu => Ok(Device::wgpu(burn::prelude::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "wgpu"))]
            Self::Wgpu => Err(Error::invalid(
                "device",
                "wgpu is not compiled in; rebuild with `--features wgpu`",
            )),
        }
    }
}

/// Sets flush-to-zero and denormals-are-zero (MXCSR FTZ | DAZ) on the calling thread, so
/// that f32 arithmetic on subnormal numbers (below 1.2e-38) runs at full speed instead of
/// through the CPU's microcode assist, at the cost of treating them as 0. A no-op off x86-64.
pub(crate) fn flush_denormals_on_this_thread() {
    #[cfg(target_arch = "x86_64")]
    {
        let mut csr: u32 = 0;
        // SAFETY: stmxcsr / ldmxcsr only read and write the SSE control register of this
        // thread; bits 15 (FTZ) and 6 (DAZ) change how subnormal results and inputs are
        // treated, nothing else.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
            csr |= (1 << 15) | (1 << 6);
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, readonly));
        }
    }
}

/// Builds rayon's global thread pool (which the CPU backends and this crate's kernels run on)
/// with denormals flushed on every worker, and flushes them on the calling thread too.
/// Why: when guidance makes the disparity distributions peaked, the softmax and its
/// gradients fill the 3-D volumes with subnormal values, and every GEMM over them slowed
/// down: a guided training step took 16-29 s against 10-13 s unguided (same scenes, 2
/// cores). Call it once at start, before anything uses rayon; returns `false` if the global
/// pool already existed (its workers then keep their settings).
pub fn configure_cpu_threads() -> bool {
    flush_denormals_on_this_thread();
    rayon::ThreadPoolBuilder::new()
        .start_handler(|_| flush_denormals_on_this_thread())
        .build_global()
        .is_ok()
}
