//! Bounded mutation fuzzing of every parser of outside data, on stable Rust: each
//! target starts from a committed seed corpus (`tests/fixtures/` and in-test seeds), applies
//! seeded mutations (bit flips, random bytes, insertions, deletions, truncation, chunk
//! copies, and numbers in the header made huge), and asserts that the parser returns `Ok` or
//! `Err` without panicking, never far slower than the median input and without a large
//! allocation on its thread (a header that claims 10^6 x 10^6 pixels must be refused before
//! anything is allocated).
//!
//! `GUIDED_STEREO_FUZZ_ITERS` sets the mutations per seed (default 1500: about 15 s in CI);
//! the closing notes report long runs.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::time::{Duration, Instant};

use guided_stereo::burn::prelude::*;
use guided_stereo::guidance::SparseHints;
use guided_stereo::rng::SplitMix64;
use guided_stereo::{Disparity, PsmNetConfig, Variant};

use crate::common::{data, fixture, peak_bytes_of};

fn iters() -> usize {
    std::env::var("GUIDED_STEREO_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1500)
}

/// One seeded mutation of `seed`.
fn mutate(seed: &[u8], rng: &mut SplitMix64) -> Vec<u8> {
    let mut v = seed.to_vec();
    let rounds = 1 + (rng.next_u64() % 4) as usize;
    for _ in 0..rounds {
        let n = v.len().max(1);
        let at = (rng.next_u64() as usize) % n;
        match rng.next_u64() % 7 {
            0 if !v.is_empty() => v[at] ^= 1 << (rng.next_u64() % 8),
            1 if !v.is_empty() => v[at] = rng.next_u64() as u8,
            2 => {
                let k = 1 + (rng.next_u64() % 16) as usize;
                let bytes: Vec<u8> = (0..k).map(|_| rng.next_u64() as u8).collect();
                v.splice(at.min(v.len())..at.min(v.len()), bytes);
            }
            3 if !v.is_empty() => {
                let end = (at + 1 + (rng.next_u64() % 64) as usize).min(v.len());
                v.drain(at..end);
            }
            4 => v.truncate(at),
            5 if v.len() > 8 => {
                let len = (1 + (rng.next_u64() % 32) as usize).min(v.len() - at);
                let chunk = v[at..at + len].to_vec();
                let to = (rng.next_u64() as usize) % v.len();
                v.splice(to..to, chunk);
            }
            _ => {
                // A decimal number in the first 64 bytes made huge (header fields).
                if let Some(p) = v.iter().take(64).position(|b| b.is_ascii_digit()) {
                    v.splice(p..p, b"999999".iter().copied());
                }
            }
        }
    }
    v
}

/// Runs `parse` on `iters()` mutations of each seed: never a panic, never far slower than
/// the typical input, never a large allocation. Returns the number of executions.
///
/// Both bounds hold on a slow or busy machine: the time is compared with the median of the
/// same run's executions, and the memory is what this thread held (`peak_bytes_of`), not
/// the process's peak, which counts the tests running beside it.
fn fuzz(name: &str, seeds: &[Vec<u8>], parse: impl Fn(&[u8])) -> usize {
    let mut rng = SplitMix64(0xF022 ^ name.len() as u64);
    let (mut runs, mut peak) = (0, 0i64);
    let mut times = Vec::new();
    for seed in seeds {
        // The seed itself, then its mutations.
        for i in 0..=iters() {
            let input = if i == 0 {
                seed.clone()
            } else {
                mutate(seed, &mut rng)
            };
            let t = Instant::now();
            let (r, bytes) = peak_bytes_of(|| catch_unwind(AssertUnwindSafe(|| parse(&input))));
            times.push((t.elapsed(), i));
            assert!(
                r.is_ok(),
                "{name}: the parser panicked on mutation {i} ({} bytes)",
                input.len()
            );
            assert!(
                bytes < 1 << 30,
                "{name}: mutation {i} ({} bytes) held {} MiB at once",
                input.len(),
                bytes >> 20
            );
            peak = peak.max(bytes);
            runs += 1;
        }
    }
    times.sort();
    let median = times[times.len() / 2].0;
    let (slowest, i) = *times.last().unwrap();
    // A parser that loops on a crafted header is thousands of times slower than the median;
    // the second is for scheduling on a busy machine.
    assert!(
        slowest <= median * 1000 + Duration::from_secs(1),
        "{name}: mutation {i} took {slowest:?} (median {median:?})"
    );
    println!(
        "fuzz {name}: {runs} executions, 0 panics, slowest {slowest:?} (median {median:?}), at most {} KiB held",
        peak >> 10
    );
    runs
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

/// PNG and PFM readers: images, disparities, hints (through a file, as users give them).
#[test]
fn fuzz_image_disparity_and_hint_readers() {
    let dir = tempfile::tempdir().unwrap();
    let mut pfm = Vec::from(&b"Pf\n4 3\n-1.0\n"[..]);
    for i in 0..12 {
        pfm.extend((i as f32 * 1.5).to_le_bytes());
    }
    let small_png = {
        let p = dir.path().join("s.png");
        let mut h = SparseHints::empty(16, 8);
        h.data[5] = 3.5;
        h.write_png(&p).unwrap();
        read(&p)
    };
    let rgb_png = {
        let p = dir.path().join("rgb.png");
        image::RgbImage::from_fn(12, 9, |x, y| image::Rgb([x as u8, y as u8, 3]))
            .save(&p)
            .unwrap();
        read(&p)
    };
    let path_pfm = dir.path().join("f.pfm");
    let path_png = dir.path().join("f.png");
    fuzz("pfm disparity", std::slice::from_ref(&pfm), |b| {
        std::fs::write(&path_pfm, b).unwrap();
        let _ = Disparity::read(&path_pfm);
        let _ = SparseHints::read(&path_pfm, 192);
    });
    fuzz(
        "png disparity / hints",
        std::slice::from_ref(&small_png),
        |b| {
            let _ = Disparity::decode_kitti_png(b.to_vec(), Path::new("f.png"));
            std::fs::write(&path_png, b).unwrap();
            let _ = SparseHints::read(&path_png, 192);
        },
    );
    fuzz("png image", &[rgb_png, small_png.clone()], |b| {
        let _ = guided_stereo::io::image::decode_rgb(b.to_vec(), Path::new("i.png"));
    });
    // A header that claims 10^6 x 10^6 pixels is refused before any allocation.
    let mut huge = Vec::from(&b"Pf\n1000000 1000000\n-1.0\n"[..]);
    huge.extend([0u8; 64]);
    std::fs::write(&path_pfm, &huge).unwrap();
    let e = Disparity::read(&path_pfm).unwrap_err().to_string();
    assert!(e.contains("1000000x1000000"), "{e}");
}

/// Checkpoints: burn safetensors (with its guidance metadata) and both PyTorch formats.
#[test]
fn fuzz_checkpoint_readers() {
    let device = Device::flex();
    let guided = guided_stereo::net::weights::GUIDED_SAFETENSORS;
    // The header (JSON with metadata and offsets) is where parsing happens: mutate a copy of
    // the first 4 KiB followed by the rest.
    let n = iters();
    let mut rng = SplitMix64(7);
    let head = 4096.min(guided.len());
    // One network, cloned for each load (a load returns a new module; the clone's tensors
    // are shared, never written): initialising 5 M parameters per mutation was most of the
    // test's time.
    let fresh = PsmNetConfig::new().init(&device).unwrap();
    let t = Instant::now();
    for i in 0..n {
        let mut b = mutate(&guided[..head], &mut rng);
        b.extend_from_slice(&guided[head..]);
        let r = catch_unwind(AssertUnwindSafe(|| {
            let _ =
                guided_stereo::net::weights::read_trained_guidance(&b, Path::new("w.safetensors"));
            let _ = guided_stereo::net::weights::load_safetensors_bytes(
                fresh.clone(),
                b,
                Path::new("w.safetensors"),
            );
        }));
        assert!(r.is_ok(), "safetensors: panic on mutation {i}");
    }
    println!(
        "fuzz safetensors: {n} executions in {:?}, 0 panics",
        t.elapsed()
    );
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.pth");
    let seeds: Vec<Vec<u8>> = ["tiny_basic_legacy.tar", "tiny_basic_zip.pth"]
        .iter()
        .map(|f| read(&fixture("..").join(f)))
        .collect();
    let basic = PsmNetConfig::new()
        .with_variant(Variant::Basic)
        .with_max_disp(16)
        .with_spp_pools([8, 4, 2, 1])
        .init(&Device::flex())
        .unwrap();
    fuzz("pytorch checkpoint", &seeds, |b| {
        std::fs::write(&p, b).unwrap();
        let _ = guided_stereo::net::weights::import_pytorch(basic.clone(), &p);
    });
}

/// TOML training configs.
#[test]
fn fuzz_training_configs() {
    let seeds: Vec<Vec<u8>> = [
        "quick_synthetic.toml",
        "guided_prior_synthetic.toml",
        "kitti2015_finetune_guided.toml",
    ]
    .iter()
    .map(|f| read(&data("..").join("configs").join(f)))
    .collect();
    fuzz("toml config", &seeds, |b| {
        let text = String::from_utf8_lossy(b);
        let _ = guided_stereo::train::TrainConfig::from_toml(&text, Path::new("c.toml"));
    });
}
