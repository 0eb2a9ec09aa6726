//! The one place that decides which instruction set the kernels run (run-time detection;
//! every kernel keeps a portable path for other CPUs and other architectures).
//!
//! The sets are nested, each wider one including the narrower ones, so that a kernel asks
//! one question (`isa >= Isa::Avx2`) and the tests can run every path this CPU has
//! ([`Isa::available`]):
//! - [`Isa::Avx2`]: AVX2 and FMA (the single-channel stencil, the colour masks of the
//!   expansion);
//! - [`Isa::Avx512`]: AVX-512F and AVX-512BW on top (the direct convolution micro-kernel,
//!   64-byte colour masks).

/// An instruction set the kernels have code for, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Isa {
    /// Plain Rust, any CPU.
    Portable,
    /// AVX2 + FMA.
    Avx2,
    /// AVX-512F + AVX-512BW, with AVX2 + FMA.
    Avx512,
}

impl Isa {
    /// The widest set this CPU has (std caches the CPUID answers, so this is cheap).
    pub(crate) fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma");
            if avx2
                && std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
            {
                return Isa::Avx512;
            }
            if avx2 {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    /// This CPU's set and every narrower one: the paths the tests run here.
    #[cfg(test)]
    pub(crate) fn available() -> Vec<Self> {
        let widest = Self::detect();
        [Isa::Portable, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|&i| i <= widest)
            .collect()
    }
}
