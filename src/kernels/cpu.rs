//! The one place that decides which instruction set the kernels run (run-time detection;
//! every kernel keeps a portable path for other CPUs and other architectures).
//!
//! The sets are nested, each wider one including the narrower ones, so that a kernel asks
//! one question (`isa >= Isa::Avx2`) and the tests can run every path this CPU has
//! ([`Isa::available`]):
//! - [`Isa::Avx2`]: AVX2 and FMA (the direct convolution's 4 x 24 sub-tiles, the
//!   single-channel stencil, the colour masks of the expansion); the two channel-lane
//!   kernels (the convolutions' weight gradient and strided forward) run at exactly this
//!   set: on AVX-512 CPUs the `gemm` crate's AVX-512 path keeps those (untimed against them
//!   there), so `GUIDED_STEREO_ISA=avx2` on an AVX-512 CPU runs them too;
//! - [`Isa::Avx512`]: AVX-512F and AVX-512BW on top (the direct convolution's 8 x 48 tile,
//!   64-byte colour masks).
//!
//! `GUIDED_STEREO_ISA=avx512|avx2|portable` caps the set ([`Isa::current`]): a CPU with
//! AVX-512 then runs the paths an AVX2-only CPU (most laptops and small robot computers)
//! would, to measure them. A value wider than the CPU has, or unknown, is an error
//! ([`Isa::from_env`]); the command line checks it at start.

use std::sync::OnceLock;

/// An instruction set the kernels have code for, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Plain Rust, any CPU.
    Portable,
    /// AVX2 + FMA.
    Avx2,
    /// AVX-512F + AVX-512BW, with AVX2 + FMA.
    Avx512,
}

/// The environment variable that caps the instruction set.
pub const ISA_VAR: &str = "GUIDED_STEREO_ISA";

impl Isa {
    /// The name `GUIDED_STEREO_ISA` and `bench --json` use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Portable => "portable",
            Self::Avx2 => "avx2",
            Self::Avx512 => "avx512",
        }
    }

    /// The widest set this CPU has (std caches the CPUID answers, so this is cheap).
    pub fn detect() -> Self {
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

    /// The cap `GUIDED_STEREO_ISA` sets, if any: an error names the variable and says what
    /// it may be when the value is unknown or wider than this CPU's set.
    pub fn from_env() -> crate::Result<Option<Self>> {
        let Ok(v) = std::env::var(ISA_VAR) else {
            return Ok(None);
        };
        let bad = |m: String| crate::Error::invalid(ISA_VAR, m);
        let isa = match v.trim().to_ascii_lowercase().as_str() {
            "portable" => Isa::Portable,
            "avx2" => Isa::Avx2,
            "avx512" => Isa::Avx512,
            "amx" | "avx512bf16" => {
                return Err(bad(format!(
                    "'{v}': this build has no bf16 kernels yet (fp32 paths: avx512, avx2, portable)"
                )))
            }
            _ => return Err(bad(format!("'{v}' (expected avx512, avx2 or portable)"))),
        };
        let cpu = Self::detect();
        if isa > cpu {
            return Err(bad(format!(
                "'{v}' but this CPU has only {} (a cap can only lower the set)",
                cpu.name()
            )));
        }
        Ok(Some(isa))
    }

    /// The set the kernels run: [`Isa::detect`], capped by `GUIDED_STEREO_ISA` (read once
    /// per process). A bad value is reported once on stderr and ignored here; the command
    /// line refuses it before running ([`Isa::from_env`]).
    pub fn current() -> Self {
        static CURRENT: OnceLock<Isa> = OnceLock::new();
        *CURRENT.get_or_init(|| match Self::from_env() {
            Ok(cap) => cap.unwrap_or_else(Self::detect),
            Err(e) => {
                eprintln!("warning: {e}; using {}", Self::detect().name());
                Self::detect()
            }
        })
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
