//! Helpers shared by the integration tests.

use std::path::{Path, PathBuf};

use guided_stereo::burn::prelude::*;

/// `tests/fixtures/psmnet_kitti2015/<name>`.
pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/psmnet_kitti2015")
        .join(name)
}

/// Runs the command line: (success, stdout, stderr).
pub fn cli(args: &[&str]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_guided-stereo"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `data/<name>` (the bundled real pairs).
pub fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data")
        .join(name)
}

/// A tensor of a safetensors fixture file as (shape, f32 values); u8/u16 are widened.
pub fn read_tensor(file: &str, name: &str) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(fixture(file)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st
        .tensor(name)
        .unwrap_or_else(|_| panic!("{file}: no tensor {name}"));
    let raw = t.data();
    let values = match t.dtype() {
        safetensors::Dtype::F32 => raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        safetensors::Dtype::U16 => raw
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]) as f32)
            .collect(),
        safetensors::Dtype::U8 => raw.iter().map(|&v| v as f32).collect(),
        d => panic!("{file}:{name}: unexpected dtype {d:?}"),
    };
    (t.shape().to_vec(), values)
}

/// A fixture tensor on `device`.
pub fn fixture_tensor<const D: usize>(file: &str, name: &str, device: &Device) -> Tensor<D> {
    let (shape, values) = read_tensor(file, name);
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Values of a tensor.
pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

/// (max |a - b|, mean |a - b|, max |b|).
pub fn diff(a: &[f32], b: &[f32]) -> (f32, f32, f32) {
    assert_eq!(a.len(), b.len(), "length");
    let mut max = 0f32;
    let mut sum = 0f64;
    let mut range = 0f32;
    for (x, y) in a.iter().zip(b) {
        let d = (x - y).abs();
        max = max.max(d);
        sum += d as f64;
        range = range.max(y.abs());
    }
    (max, (sum / a.len() as f64) as f32, range)
}

/// The test binary's allocator: the system's, counting the bytes each thread holds, so that a
/// test can bound what the code it runs on its own thread allocates whatever the tests
/// beside it do (the process's peak RSS counts every test running at the time).
pub struct CountingAlloc;

thread_local! {
    // Const-initialised, no destructor: using them never allocates.
    static LIVE: std::cell::Cell<i64> = const { std::cell::Cell::new(0) };
    static PEAK: std::cell::Cell<i64> = const { std::cell::Cell::new(0) };
}

fn count(delta: i64) {
    // `try_with`: nothing is counted while a thread's locals are torn down.
    let _ = LIVE.try_with(|l| {
        let v = l.get() + delta;
        l.set(v);
        let _ = PEAK.try_with(|p| p.set(p.get().max(v)));
    });
}

// SAFETY: every call forwards to the system allocator with the caller's layout and pointer
// unchanged; the counting touches only this thread's const-initialised cells.
unsafe impl std::alloc::GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        count(layout.size() as i64);
        // SAFETY: the caller's contract for `alloc` is passed on as it is.
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        count(layout.size() as i64);
        // SAFETY: as for `alloc`.
        unsafe { std::alloc::System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        count(-(layout.size() as i64));
        // SAFETY: `ptr` came from this allocator (so from `System`) with `layout`.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new: usize) -> *mut u8 {
        count(new as i64 - layout.size() as i64);
        // SAFETY: `ptr` came from `System` with `layout`; the caller's contract holds.
        unsafe { std::alloc::System.realloc(ptr, layout, new) }
    }
}

/// The most bytes the calling thread held at once while `f` ran, above what it held before
/// (frees of memory that other threads allocated count as this thread's, so the figure can
/// only be lower than the truth by those).
pub fn peak_bytes_of<R>(f: impl FnOnce() -> R) -> (R, i64) {
    let base = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(base));
    let r = f();
    (r, PEAK.with(|p| p.get()) - base)
}
