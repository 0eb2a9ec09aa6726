//! Throughput of `vdpbf16ps` against `vfmadd231ps` (zmm) on this CPU, one thread: 12
//! independent accumulators, so that latency does not limit either. Not part of the crate.
//!
//!   rustc -O --edition 2021 docs/results/avx512_bf16/throughput.rs -o /tmp/throughput && /tmp/throughput
use std::arch::x86_64::*;
use std::time::Instant;

const ACC: usize = 12;

#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn dot_products(n: usize) -> f32 {
    let mut acc = [_mm512_setzero_ps(); ACC];
    let a: __m512bh = std::mem::transmute(_mm512_set1_epi32(0x3f80_3f80));
    for _ in 0..n {
        for v in acc.iter_mut() {
            *v = _mm512_dpbf16_ps(*v, a, a);
        }
        std::arch::asm!("", options(nomem, nostack));
    }
    acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
}

#[target_feature(enable = "avx512f")]
unsafe fn fmas(n: usize) -> f32 {
    let mut acc = [_mm512_setzero_ps(); ACC];
    let a = _mm512_set1_ps(1.0);
    for _ in 0..n {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_ps(a, a, *v);
        }
        std::arch::asm!("", options(nomem, nostack));
    }
    acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
}

fn main() {
    assert!(is_x86_feature_detected!("avx512bf16"), "this CPU has no AVX512-BF16");
    let n = 50_000_000;
    let instr = (ACC * n) as f64;
    for round in 1..=3 {
        let t = Instant::now();
        let s1 = unsafe { dot_products(n) };
        let dp = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let s2 = unsafe { fmas(n) };
        let fma = t.elapsed().as_secs_f64();
        std::hint::black_box((s1, s2));
        println!(
            "round {round}: vdpbf16ps {:.2} G/s ({:.1} G multiply-adds/s), vfmadd231ps {:.2} G/s \
             ({:.1} G multiply-adds/s): dot products / FMA multiply-adds {:.2}",
            instr / dp / 1e9,
            32.0 * instr / dp / 1e9,
            instr / fma / 1e9,
            16.0 * instr / fma / 1e9,
            (32.0 / dp) / (16.0 / fma)
        );
    }
}
