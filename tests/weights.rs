//! Import of official PyTorch checkpoints: both file formats, every key placed where it
//! belongs, and clear errors for files that do not fit.

use std::collections::BTreeMap;
use std::path::PathBuf;

use guided_stereo::burn::prelude::*;
use guided_stereo::burn::store::{BurnToPyTorchAdapter, ModuleSnapshot};
use guided_stereo::net::weights::{
    import_pytorch, load_safetensors, save_safetensors, torch_to_burn_key,
};
use guided_stereo::{PsmNetConfig, Variant};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// Every parameter of `net` as burn path -> f32 values (BN gamma/beta under torch names).
fn tensors(net: &guided_stereo::PsmNet) -> BTreeMap<String, Vec<f32>> {
    net.collect(None, Some(Box::new(BurnToPyTorchAdapter)), true)
        .into_iter()
        .map(|t| {
            let name = t.name.clone();
            let bytes = t.to_bytes().unwrap();
            let v = bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (name, v)
        })
        .collect()
}

/// Imports `tiny_<variant>_<format>` and checks every tensor against the shared storage.
fn check_tiny(variant: Variant, file: &str, offsets: &str) {
    let device = Device::flex();
    let net = PsmNetConfig::new()
        .with_variant(variant)
        .init(&device)
        .unwrap();
    let (net, report) = import_pytorch(net, &fixture(file)).unwrap();
    let storage: Vec<f32> = (0..400_000u64)
        .map(|i| (((i * 7919) % 10007) as f64 / 10007.0 - 0.5) as f32)
        .collect();
    let offsets: BTreeMap<String, (usize, Vec<usize>)> =
        serde_json::from_str(&std::fs::read_to_string(fixture(offsets)).unwrap()).unwrap();
    let ours = tensors(&net);
    assert_eq!(report.applied, offsets.len(), "{file}");
    assert_eq!(ours.len(), offsets.len(), "{file}: model tensor count");
    for (key, (off, shape)) in &offsets {
        let path = torch_to_burn_key(key).unwrap().unwrap();
        let got = ours
            .get(&path)
            .unwrap_or_else(|| panic!("{file}: {key} -> {path} not in model"));
        let n: usize = shape.iter().product();
        assert_eq!(got.len(), n, "{key}");
        assert!(
            got[..] == storage[*off..off + n],
            "{file}: values of {key} misplaced"
        );
    }
}

#[test]
fn legacy_and_zip_checkpoints_place_every_tensor() {
    check_tiny(
        Variant::Stacked,
        "tiny_stacked_legacy.tar",
        "tiny_stacked_offsets.json",
    );
    check_tiny(
        Variant::Stacked,
        "tiny_stacked_zip.pth",
        "tiny_stacked_offsets.json",
    );
    check_tiny(
        Variant::Basic,
        "tiny_basic_legacy.tar",
        "tiny_basic_offsets.json",
    );
    check_tiny(
        Variant::Basic,
        "tiny_basic_zip.pth",
        "tiny_basic_offsets.json",
    );
}

#[test]
fn parameter_counts_match_spec() {
    // SPEC §1: 5,224,768 (stacked) and 3,672,896 (basic) learnable parameters; burn also
    // counts BatchNorm running mean/var (11,200 and 7,488 values).
    let device = Device::flex();
    let stacked = PsmNetConfig::new().init(&device).unwrap();
    assert_eq!(stacked.num_params(), 5_224_768 + 11_200);
    let basic = PsmNetConfig::new()
        .with_variant(Variant::Basic)
        .init(&device)
        .unwrap();
    let bn: usize = tensors(&basic)
        .iter()
        .filter(|(k, _)| k.ends_with("running_mean") || k.ends_with("running_var"))
        .map(|(_, v)| v.len())
        .sum();
    assert_eq!(basic.num_params() - bn, 3_672_896);
}

#[test]
fn safetensors_round_trip_is_exact() {
    let device = Device::flex();
    let net = PsmNetConfig::new().init(&device).unwrap();
    let (net, _) = import_pytorch(net, &fixture("tiny_stacked_zip.pth")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    save_safetensors(&net, &path).unwrap();
    let fresh = PsmNetConfig::new().init(&device).unwrap();
    let back = load_safetensors(fresh, &path).unwrap();
    assert!(tensors(&net) == tensors(&back));
}

fn import_err(variant: Variant, path: &std::path::Path) -> String {
    let net = PsmNetConfig::new()
        .with_variant(variant)
        .init(&Device::flex())
        .unwrap();
    import_pytorch(net, path).unwrap_err().to_string()
}

#[test]
fn wrong_checkpoints_give_errors_that_name_the_problem() {
    let e = import_err(Variant::Stacked, &fixture("bad_key.pth"));
    assert!(
        e.contains("bad_key.pth") && e.contains("module.fc.weight"),
        "{e}"
    );

    let e = import_err(Variant::Stacked, &fixture("bad_shape.pth"));
    assert!(
        e.contains("feature_extraction.firstconv.0.conv.weight") && e.contains("16, 3, 3, 3"),
        "{e}"
    );

    // A checkpoint of the other architecture: keys of the file unused, model keys missing.
    let e = import_err(Variant::Basic, &fixture("tiny_stacked_zip.pth"));
    assert!(
        e.contains("not used by the model") && e.contains("not in the file"),
        "{e}"
    );
    assert!(e.contains("looks like a 'stacked' checkpoint"), "{e}");

    // Truncated files, both formats.
    let dir = tempfile::tempdir().unwrap();
    for name in ["tiny_stacked_zip.pth", "tiny_stacked_legacy.tar"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let cut = dir.path().join(format!("cut_{name}"));
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let e = import_err(Variant::Stacked, &cut);
        assert!(e.contains(&format!("cut_{name}")), "{e}");
    }

    // Not a checkpoint at all, and no file.
    let junk = dir.path().join("junk.pth");
    std::fs::write(&junk, b"hello").unwrap();
    let e = import_err(Variant::Stacked, &junk);
    assert!(e.contains("junk.pth"), "{e}");
    let e = import_err(Variant::Stacked, &dir.path().join("missing.pth"));
    assert!(
        e.contains("missing.pth") && e.contains("no such file"),
        "{e}"
    );

    // A truncated safetensors file.
    let st = dir.path().join("t.safetensors");
    std::fs::write(&st, b"\x10\0\0\0\0\0\0\0{").unwrap();
    let net = PsmNetConfig::new().init(&Device::flex()).unwrap();
    let e = load_safetensors(net, &st).unwrap_err().to_string();
    assert!(
        e.contains("t.safetensors") && e.contains("not a safetensors"),
        "{e}"
    );
}

#[test]
fn embedded_checkpoints_are_the_documented_files() {
    use sha2::Digest;
    let readme = std::fs::read_to_string(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("checkpoints/README.md"),
    )
    .unwrap();
    for bytes in [
        guided_stereo::net::weights::KITTI2015_SAFETENSORS,
        guided_stereo::net::weights::GUIDED_FS_SAFETENSORS,
    ] {
        let sha = format!("{:x}", sha2::Sha256::digest(bytes));
        assert!(
            readme.contains(&sha),
            "checkpoints/README.md does not list sha256 {sha}"
        );
    }
}

/// The guided checkpoint records the guidance of its recipe, and inference picks it up.
#[test]
fn the_guided_checkpoint_records_the_guidance_it_was_trained_with() {
    use guided_stereo::guidance::{GuidanceConfig, GuidanceMode};
    use guided_stereo::train::TrainConfig;
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let recipe = TrainConfig::read(&root.join("configs/guided_fs_stage2.toml")).unwrap();
    let model = guided_stereo::StereoModel::load(
        &guided_stereo::PsmNetConfig::new(),
        guided_stereo::WeightsSource::GuidedFs,
        &Device::flex(),
    )
    .unwrap();
    let g = model.trained_guidance.clone().expect("trained guidance");
    assert_eq!(g.mode, GuidanceMode::Fs);
    let r = recipe.guidance.layer;
    assert_eq!((g.h, g.w, g.v, g.b), (r.h, r.w, r.v, r.b));
    assert_eq!((g.tau, g.length), (r.tau, r.length));
    let used = model.resolve_guidance(GuidanceConfig::new().with_mode(GuidanceMode::Fs));
    assert_eq!((used.h, used.w, used.v, used.b), (r.h, r.w, r.v, r.b));
}
