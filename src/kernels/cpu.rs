//! The one place that decides which instruction set the kernels run (run-time detection;
//! every kernel keeps a portable path for other CPUs and other architectures).
//!
//! An [`Isa`] names a set of capabilities ([`Features`]); a kernel asks for the capability
//! it uses (`isa.has_avx2()`), never for an order between sets, so that a set that is not a
//! superset of another (NEON, AVX-VNNI, a CPU with AMX but a cap below it) has a place. The
//! tests run every set this CPU has ([`Isa::available`]: the named sets whose capabilities
//! it has). The named sets today:
//! - [`Isa::Avx2`]: AVX2 and FMA (the direct convolution's 4 x 24 sub-tiles, the
//!   single-channel stencil, the colour masks of the expansion, the channel-lane weight
//!   gradient on every wider set too); the channel-lane strided forward runs at exactly this
//!   set (on AVX-512 CPUs the `gemm` crate's AVX-512 path was as fast: `strided.rs`);
//! - [`Isa::Avx512`]: AVX-512F and AVX-512BW on top (the direct convolution's 8 x 48 tile,
//!   64-byte colour masks);
//! - [`Isa::Avx512Bf16`]: AVX512-BF16 on top (`vdpbf16ps`, 16 lanes of two-term bf16 dot
//!   products summed in fp32: AMD Zen 4 and 5, Intel Cooper Lake). Only the bf16
//!   convolutions use it ([`Precision::Bf16`], `kernels/conv3d/avx512_bf16.rs`); where it pays
//!   is a property of the vendor, not of the set ([`Isa::bf16_dots_pay`]);
//! - [`Isa::Amx`]: AMX tiles with bf16 dot products (AMX-TILE, AMX-BF16) on top, and Linux's
//!   permission to use the tile data (`arch_prctl(ARCH_REQ_XCOMP_PERM)`: without it the first
//!   tile instruction kills the process). Only the bf16 convolutions use it
//!   ([`Precision::Bf16`], `kernels/conv3d/amx.rs`); fp32 work runs the AVX-512 paths.
//!
//! `GUIDED_STEREO_ISA=amx|avx512bf16|avx512|avx2|portable` caps the set ([`Isa::current`]): a CPU with
//! AVX-512 then runs the paths an AVX2-only CPU (most laptops and small robot computers)
//! would, to measure them. A value wider than the CPU has, or unknown, is an error
//! ([`Isa::from_env`]); the command line checks it at start.
//!
//! The arithmetic of the convolutions, [`Precision`], is chosen here too (process-wide, as the
//! instruction set): fp32 by default, bf16 on request where the set reaches AVX512-BF16,
//! `auto` where it was measured faster ([`Precision::auto`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

/// A named set of instruction-set capabilities the kernels have code for
/// ([`Isa::features`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// Plain Rust, any CPU.
    Portable,
    /// AVX2 + FMA.
    Avx2,
    /// AVX-512F + AVX-512BW, with AVX2 + FMA.
    Avx512,
    /// AVX512-BF16, with AVX-512.
    Avx512Bf16,
    /// AMX-TILE + AMX-BF16 with the tile-data permission granted, with AVX512-BF16.
    Amx,
}

/// The capabilities the kernels ask for, each a CPU feature (or group of features that
/// only come together) with code behind it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Features {
    /// AVX2 and FMA.
    pub avx2: bool,
    /// AVX-512F and AVX-512BW.
    pub avx512: bool,
    /// AVX512-BF16 (`vdpbf16ps`).
    pub avx512_bf16: bool,
    /// AMX-TILE and AMX-BF16, with Linux's tile-data permission granted.
    pub amx: bool,
}

impl Features {
    /// Whether every capability of `self` is in `other`.
    pub fn within(self, other: Features) -> bool {
        (!self.avx2 || other.avx2)
            && (!self.avx512 || other.avx512)
            && (!self.avx512_bf16 || other.avx512_bf16)
            && (!self.amx || other.amx)
    }
}

/// The environment variable that caps the instruction set.
pub const ISA_VAR: &str = "GUIDED_STEREO_ISA";

impl Isa {
    /// Every named set, in the order `GUIDED_STEREO_ISA`'s message lists them (widest first).
    pub const ALL: [Isa; 5] = [
        Isa::Amx,
        Isa::Avx512Bf16,
        Isa::Avx512,
        Isa::Avx2,
        Isa::Portable,
    ];

    /// The capabilities of the set.
    pub fn features(self) -> Features {
        let avx2 = !matches!(self, Self::Portable);
        let avx512 = matches!(self, Self::Avx512 | Self::Avx512Bf16 | Self::Amx);
        let avx512_bf16 = matches!(self, Self::Avx512Bf16 | Self::Amx);
        Features {
            avx2,
            avx512,
            avx512_bf16,
            amx: self == Self::Amx,
        }
    }

    /// Whether the set has AVX2 and FMA.
    pub fn has_avx2(self) -> bool {
        self.features().avx2
    }

    /// Whether the set has AVX-512F and AVX-512BW.
    pub fn has_avx512(self) -> bool {
        self.features().avx512
    }

    /// Whether the set has AVX512-BF16.
    pub fn has_avx512_bf16(self) -> bool {
        self.features().avx512_bf16
    }

    /// Whether the set has AMX tiles (with the permission to use them).
    pub fn has_amx(self) -> bool {
        self.features().amx
    }

    /// Whether every capability of `self` is in `other` (a cap can only remove some).
    pub fn within(self, other: Isa) -> bool {
        self.features().within(other.features())
    }

    /// The name `GUIDED_STEREO_ISA` and `bench --json` use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Portable => "portable",
            Self::Avx2 => "avx2",
            Self::Avx512 => "avx512",
            Self::Avx512Bf16 => "avx512bf16",
            Self::Amx => "amx",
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
                if !std::arch::is_x86_feature_detected!("avx512bf16") {
                    return Isa::Avx512;
                }
                return if amx_granted() {
                    Isa::Amx
                } else {
                    Isa::Avx512Bf16
                };
            }
            if avx2 {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    /// Whether this CPU's `vdpbf16ps` (AVX512-BF16 dot products) beats its fp32 FMAs, so that
    /// the AVX512-BF16 kernels are worth running without AMX: on AMD (Zen 4 and 5 run it at
    /// the FMA's rate, two multiply-adds a lane), not on Intel (a quarter of the FMA's rate on
    /// Sapphire Rapids). Measured both ways: [`Precision::auto`].
    pub fn bf16_dots_pay() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512bf16") && vendor_is_amd()
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// The cap `GUIDED_STEREO_ISA` sets, if any: an error names the variable and says what
    /// it may be when the value is unknown or wider than this CPU's set.
    pub fn from_env() -> crate::Result<Option<Self>> {
        let Ok(v) = std::env::var(ISA_VAR) else {
            return Ok(None);
        };
        let bad = |m: String| crate::Error::invalid(ISA_VAR, m);
        let wanted = v.trim().to_ascii_lowercase();
        let Some(isa) = Self::ALL.into_iter().find(|i| i.name() == wanted) else {
            let names: Vec<&str> = Self::ALL.iter().map(|i| i.name()).collect();
            let (last, rest) = names.split_last().expect("named sets");
            return Err(bad(format!(
                "'{v}' (expected {} or {last})",
                rest.join(", ")
            )));
        };
        let cpu = Self::detect();
        if !isa.within(cpu) {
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

    /// Every named set whose capabilities this CPU has, narrowest first: the paths the tests
    /// run here.
    #[cfg(test)]
    pub(crate) fn available() -> Vec<Self> {
        let cpu = Self::detect();
        let mut sets: Vec<Self> = Self::ALL.into_iter().filter(|i| i.within(cpu)).collect();
        sets.reverse();
        sets
    }
}

/// The variable naming the file that [`test_skipped`] appends to (`.ci/run` sets it, then
/// prints and counts the lines).
pub const SKIP_LOG_VAR: &str = "GUIDED_STEREO_SKIP_LOG";

/// Says that a part of a test did not run because this CPU lacks what it tests (an
/// instruction set, a second path to compare with): `SKIPPED <test>: <reason>` on stderr, and
/// the same line appended to the file [`SKIP_LOG_VAR`] names, so that a suite that passes on a
/// CPU without AMX or AVX-512 says what it did not check. The test is the current thread's
/// name (the test harness names each test's thread after it). For the test suites only.
#[doc(hidden)]
pub fn test_skipped(reason: &str) {
    let thread = std::thread::current();
    let line = format!("{}: {reason}", thread.name().unwrap_or("(unnamed test)"));
    eprintln!("SKIPPED {line}");
    if let Some(path) = std::env::var_os(SKIP_LOG_VAR) {
        use std::io::Write;
        // One short line per write with O_APPEND: lines of parallel tests do not interleave.
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
        {
            let _ = f.write_all(format!("{line}\n").as_bytes());
        }
    }
}

/// Whether this CPU has AMX-TILE and AMX-BF16 (CPUID leaf 7) and Linux grants the process the
/// tile data (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`), asked once. The request
/// must come before any tile instruction; where it is refused (an older kernel) the CPU counts
/// as AVX-512 only.
#[cfg(target_arch = "x86_64")]
fn amx_granted() -> bool {
    static GRANTED: OnceLock<bool> = OnceLock::new();
    *GRANTED.get_or_init(|| {
        let leaf7 = std::arch::x86_64::__cpuid_count(7, 0);
        let (bf16, tile) = ((leaf7.edx >> 22) & 1 == 1, (leaf7.edx >> 24) & 1 == 1);
        bf16 && tile && request_tile_data()
    })
}

/// Whether CPUID names AMD as the vendor ("AuthenticAMD", leaf 0).
#[cfg(target_arch = "x86_64")]
fn vendor_is_amd() -> bool {
    let l0 = std::arch::x86_64::__cpuid(0);
    [l0.ebx, l0.edx, l0.ecx]
        .iter()
        .flat_map(|r| r.to_le_bytes())
        .eq(*b"AuthenticAMD")
}

/// `arch_prctl(ARCH_REQ_XCOMP_PERM = 0x1023, XFEATURE_XTILEDATA = 18)`: 0 when granted.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_data() -> bool {
    let ret: isize;
    // SAFETY: the arch_prctl system call (158) with these arguments only changes the
    // process's permission to use AMX tile state; it reads and writes no memory of ours.
    // `syscall` clobbers rcx and r11, declared here.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") 158isize => ret,
            in("rdi") 0x1023usize,
            in("rsi") 18usize,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

/// Other systems: no tile-data request is made, so the AMX kernels never run.
#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_data() -> bool {
    false
}

/// The arithmetic the convolutions compute in. Activations, BatchNorm, the soft-argmin and
/// everything outside the convolutions stay fp32 either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// fp32 everywhere: the same results on every CPU (to rounding order), parity with the
    /// official code. The default, for that reason.
    #[default]
    Fp32,
    /// Convolution inputs and weights rounded to bf16 (8 bits of mantissa), products summed in
    /// fp32 (on AMX tiles, else with AVX512-BF16 dot products); outputs fp32. Only where
    /// [`Isa::current`] reaches [`Isa::Avx512Bf16`].
    Bf16,
}

static BF16: AtomicBool = AtomicBool::new(false);

/// What the convolutions compute for, where [`Precision::auto_for`] weighs bf16 differently:
/// some CPUs have fast bf16 forward kernels but fp32 weight gradients.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Workload {
    /// Forward passes only (`infer`, `eval`, `demo`, `bench`, the Python package).
    Inference,
    /// Forward and backward passes (`train`).
    Training,
}

impl Precision {
    /// The name `--precision` and `--json` use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Fp32 => "fp32",
            Self::Bf16 => "bf16",
        }
    }

    /// bf16 where the kernels' set reaches AMX, or AVX512-BF16 on a CPU where its dot
    /// products pay ([`Isa::bf16_dots_pay`]: AMD), else fp32: what `--precision auto` picks
    /// for inference ([`Precision::auto_for`] for training).
    /// Decision, measured both ways on 2 cores, eval 256x512:
    /// - AMD EPYC (Zen 4: family 25 model 17, AVX512-BF16, no AMX), 2026-12-20: bf16 1.59 /
    ///   1.75 s against fp32 2.58 / 2.96 s (min / median; `benches/compare_torch.py --quick
    ///   --bf16 on`, `docs/results/zen4_bf16/compare_torch_quick.txt`), the bundled demo's
    ///   unguided forward 5.56 s against 10.69 s, at fp32's accuracy to 0.0076 px mean.
    /// - Sapphire Rapids forced to AVX512-BF16: one core retires 1.2-1.6 G `vdpbf16ps` a
    ///   second against 5.7-6.6 G FMAs (`docs/results/avx512_bf16/throughput.txt`), so bf16
    ///   took 2.87 / 2.81 s against fp32 1.98 / 1.95 s
    ///   (`docs/results/avx512_bf16/eval_avx512bf16.jsonl`); Intel CPUs without AMX (Cooper
    ///   Lake) stay fp32 unmeasured.
    ///
    /// Without either set bf16 would be slower still (PyTorch's bf16 autocast on an AVX2-only
    /// CPU took over 100x its fp32 time, `docs/results/avx2_asm/`).
    pub fn auto() -> Self {
        Self::auto_for(Workload::Inference)
    }

    /// [`Precision::auto`] for `work`. Training is bf16 only with AMX: on AVX512-BF16 the
    /// weight gradients stay fp32 (`kernels/conv3d/avx512_bf16.rs`), and the Zen 4 above took
    /// 10.67 / 10.72 s a 256x512 step in bf16 against 9.24 / 10.78 s in fp32, with a higher
    /// peak RSS (2676 MiB, `docs/results/zen4_bf16/`): no gain.
    pub fn auto_for(work: Workload) -> Self {
        match (Isa::current(), work) {
            (Isa::Amx, _) => Self::Bf16,
            (Isa::Avx512Bf16, Workload::Inference) if Isa::bf16_dots_pay() => Self::Bf16,
            _ => Self::Fp32,
        }
    }

    /// Why [`Precision::auto_for`] picks what it picks here, for the line `--precision auto`
    /// prints on stderr.
    pub fn auto_reason(work: Workload) -> &'static str {
        match (Self::auto_for(work), Isa::current()) {
            (Self::Bf16, Isa::Amx) => "AMX",
            (Self::Bf16, _) => "AVX512-BF16 on AMD, measured 1.6-1.9x faster than fp32",
            (_, Isa::Avx512Bf16) if Isa::bf16_dots_pay() => {
                "no AMX; training with AVX512-BF16 alone measured no faster than fp32, \
                 --precision bf16 runs it"
            }
            (_, Isa::Avx512Bf16) => {
                "no AMX; AVX512-BF16 alone measured slower than fp32 on Intel, --precision bf16 runs it"
            }
            _ => "no AMX",
        }
    }

    /// The precision the convolutions run now ([`Precision::set`]; fp32 until then).
    pub fn current() -> Self {
        if BF16.load(Ordering::Relaxed) {
            Self::Bf16
        } else {
            Self::Fp32
        }
    }

    /// Makes the convolutions of this process compute in `self` from now on (a process-wide
    /// switch, as `GUIDED_STEREO_ISA`). bf16 is refused where [`Isa::current`] has neither
    /// AMX nor AVX512-BF16, naming what this CPU has, rather than running it slowly or
    /// silently in fp32.
    pub fn set(self) -> crate::Result<()> {
        if self == Self::Bf16 && !Isa::current().has_avx512_bf16() {
            return Err(crate::Error::invalid(
                "precision",
                format!(
                    "bf16 needs AVX512-BF16 or AMX; the kernels here run {} (this CPU: {}); \
                     use fp32 or auto",
                    Isa::current().name(),
                    Isa::detect().name()
                ),
            ));
        }
        BF16.store(self == Self::Bf16, Ordering::Relaxed);
        Ok(())
    }
}

impl std::str::FromStr for Precision {
    type Err = crate::Error;
    /// `fp32`, `bf16`, or `auto` ([`Precision::auto`]).
    fn from_str(s: &str) -> crate::Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "fp32" | "f32" => Ok(Self::Fp32),
            "bf16" => Ok(Self::Bf16),
            "auto" => Ok(Self::auto()),
            other => Err(crate::Error::invalid(
                "precision",
                format!("'{other}' (expected fp32, bf16 or auto)"),
            )),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How the fp32 stride-1 3x3x3 convolutions (most of the aggregation's arithmetic) are
/// computed: the direct kernel (`kernels/conv3d/direct.rs`) or Winograd F(4x4x4, 3x3x3) /
/// F(2x2x2, 3x3x3) (`kernels/conv3d/winograd/`), 8x / 3.4x fewer multiplications at a
/// rounding difference of up to 4e-5 / 8e-7 relative per layer. A process-wide switch, as
/// [`Precision`]; bf16 convolutions are unaffected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Conv3dAlgorithm {
    /// Winograd where it was measured faster than the direct kernel: fp32 on CPUs whose
    /// kernels run AVX2 (not AVX-512, where it is unmeasured). The default.
    #[default]
    Auto,
    /// The direct kernel everywhere: the same bits as before Winograd existed (the parity
    /// figures against the official code were measured this way).
    Direct,
    /// Winograd wherever its kernel runs (AVX2 or wider), also where it is unmeasured.
    Winograd,
}

static CONV3D: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

impl Conv3dAlgorithm {
    /// The name `--conv3d` and `--json` use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Direct => "direct",
            Self::Winograd => "winograd",
        }
    }

    /// The algorithm the convolutions run now ([`Conv3dAlgorithm::set`]; `Auto` until then).
    pub fn current() -> Self {
        match CONV3D.load(Ordering::Relaxed) {
            1 => Self::Direct,
            2 => Self::Winograd,
            _ => Self::Auto,
        }
    }

    /// Makes the convolutions of this process use `self` from now on.
    pub fn set(self) {
        let v = match self {
            Self::Auto => 0,
            Self::Direct => 1,
            Self::Winograd => 2,
        };
        CONV3D.store(v, Ordering::Relaxed);
    }

    /// What the fp32 stride-1 3x3x3 convolutions run now, `Direct` or `Winograd` (`Auto`
    /// resolved for [`Isa::current`]; `Direct` under bf16, whose kernels are direct): the
    /// value `--json` reports.
    pub fn in_effect() -> Self {
        if Precision::current() == Precision::Fp32 && Self::current().runs_winograd(Isa::current())
        {
            Self::Winograd
        } else {
            Self::Direct
        }
    }

    /// Whether fp32 stride-1 3x3x3 convolutions run Winograd when the kernels run `isa`.
    /// Decision (`Auto`): measured faster than the direct kernel on the AVX2-only AMD EPYC
    /// (Zen 1), README "Speed", `docs/results/winograd/`, and on an AVX-512 AMD EPYC without
    /// AMX (Zen 5: the 3-D layers 0.49-0.79x with F(4, 3), a whole Motorcycle frame 4.16 s
    /// against 5.71 s, the EPE the same to 4 decimals; `docs/results/winograd_avx512/`). On
    /// AMX CPUs (Sapphire Rapids) it is unmeasured, so the direct kernel's 8 x 48 AVX-512
    /// tile stays there until a measurement says otherwise.
    pub fn runs_winograd(self, isa: Isa) -> bool {
        match self {
            Self::Auto => isa.has_avx2() && !isa.has_amx(),
            Self::Direct => false,
            Self::Winograd => isa.has_avx2(),
        }
    }
}

impl std::str::FromStr for Conv3dAlgorithm {
    type Err = crate::Error;
    /// `auto`, `direct` or `winograd`.
    fn from_str(s: &str) -> crate::Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "direct" => Ok(Self::Direct),
            "winograd" => Ok(Self::Winograd),
            other => Err(crate::Error::invalid(
                "conv3d",
                format!("'{other}' (expected auto, direct or winograd)"),
            )),
        }
    }
}

impl std::fmt::Display for Conv3dAlgorithm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sets_are_capabilities_and_caps_only_remove_them() {
        let f = |i: Isa| i.features();
        assert_eq!(f(Isa::Portable), Features::default());
        assert!(f(Isa::Avx2).avx2 && !f(Isa::Avx2).avx512);
        assert!(Isa::Avx512.has_avx512() && !Isa::Avx512.has_avx512_bf16());
        assert!(Isa::Avx512Bf16.has_avx512_bf16() && !Isa::Avx512Bf16.has_amx());
        assert!(Isa::Amx.has_amx() && Isa::Amx.has_avx2());
        for a in Isa::ALL {
            assert!(Isa::Portable.within(a) && a.within(a) && a.within(Isa::Amx));
            assert_eq!(a.within(Isa::Portable), a == Isa::Portable, "{a:?}");
        }
        assert!(Isa::Avx2.within(Isa::Avx512) && !Isa::Avx512.within(Isa::Avx2));
        // A capability set that is no named set's superset: within only what has it all.
        let vnni_like = Features {
            avx2: true,
            amx: true,
            ..Features::default()
        };
        assert!(!vnni_like.within(Isa::Avx512Bf16.features()));
        assert!(vnni_like.within(Isa::Amx.features()));
        // The tests' paths: every named set within this CPU's, narrowest first.
        let here = Isa::available();
        assert_eq!(here[0], Isa::Portable);
        assert_eq!(*here.last().unwrap(), Isa::detect());
        assert!(here.iter().all(|i| i.within(Isa::detect())));
    }
}
