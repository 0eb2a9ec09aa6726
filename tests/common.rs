//! Helpers shared by the integration tests.

use std::path::{Path, PathBuf};

use guided_stereo::burn::prelude::*;

/// `tests/fixtures/psmnet_kitti2015/<name>`.
pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/psmnet_kitti2015")
        .join(name)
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
