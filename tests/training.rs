//! Training on the CPU backend with tiny configs: learning happens, the warping loss means
//! what it should, gradients reach every trainable parameter, resume is exact, Ctrl-C saves,
//! and config errors name the field.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use guided_stereo::burn::module::{Module, ModuleVisitor, Param};
use guided_stereo::burn::optim::GradientsParams;
use guided_stereo::burn::prelude::*;
use guided_stereo::burn::store::{BurnToPyTorchAdapter, ModuleSnapshot};
use guided_stereo::data::{generate, SyntheticConfig};
use guided_stereo::train::loss::self_supervised::photometric_loss;
use guided_stereo::train::{TrainConfig, Trainer};

use crate::common::values;

fn tiny(extra: &str) -> TrainConfig {
    let text = format!(
        r#"
name = "tiny"
seed = 7
steps = 4
[model]
max_disp = 16
spp_pools = [8, 4, 2, 1]
init = "random"
[guidance]
mode = "fs"
learnable = true
h = 5.0
w = 8.0
v = 10.0
b = 1.0
tau = 10.0
length = 6
[data]
train = {{ kind = "synthetic", width = 96, height = 48, min_disp = 1.0, max_disp = 14.0, layers = 2, count = 3 }}
val_fraction = 0.0
crop = [32, 64]
batch_size = 1
[checkpoint]
every = 2
validate_every = 0
{extra}
"#
    );
    TrainConfig::from_toml(&text, Path::new("tiny.toml")).unwrap()
}

fn weights_of(t: &Trainer) -> Vec<(String, Vec<f32>)> {
    t.model
        .valid()
        .collect(None, Some(Box::new(BurnToPyTorchAdapter)), true)
        .into_iter()
        .map(|p| {
            let b = p.to_bytes().unwrap();
            let v = b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (p.name.clone(), v)
        })
        .collect()
}

#[test]
fn loss_decreases_when_overfitting_a_tiny_synthetic_batch() {
    let mut cfg = tiny("");
    // One scene, cropped whole, no augmentation: the same batch every step.
    if let guided_stereo::data::DatasetConfig::Synthetic { config, count, .. } = &mut cfg.data.train
    {
        config.width = 64;
        config.height = 32;
        *count = 1;
    }
    cfg.steps = 40;
    cfg.optim.lr = 2e-3;
    cfg.checkpoint.every = 1000;
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(cfg, dir.path(), false).unwrap();
    let mut losses = Vec::new();
    t.run(&AtomicBool::new(false), |l| losses.extend(l.loss))
        .unwrap();
    let first = losses[..3].iter().sum::<f64>() / 3.0;
    let last = losses[losses.len() - 5..].iter().sum::<f64>() / 5.0;
    println!("overfit: first {first:.3}, last {last:.3}");
    assert!(last < 0.5 * first, "loss {first} -> {last}");
    assert!(dir.path().join("curves.png").is_file());
}

#[test]
fn warping_loss_is_near_zero_for_the_true_disparity_and_larger_for_a_wrong_one() {
    let device = Device::flex();
    let p = generate(
        &SyntheticConfig {
            width: 128,
            height: 64,
            min_disp: 2.0,
            max_disp: 20.0,
            layers: 3,
            weak_texture: 0.0,
            slant: 0.0,
            thin: 0.0,
            curve: 0.0,
            texture_contrast: 1.0,
            camouflage: 0.0,
        },
        11,
    );
    let raw = |img| guided_stereo::inference::raw_tensor(img, &device);
    let (l, r) = (raw(&p.left), raw(&p.right));
    let gt = Tensor::<3>::from_data(
        TensorData::new(p.disparity.data.clone(), [1, 64, 128]),
        &device,
    );
    let loss = |d: Tensor<3>| values(photometric_loss(l.clone(), r.clone(), d, 0.85))[0];
    let true_loss = loss(gt.clone());
    let shifted = loss(gt.clone() + 3.0);
    let zero = loss(gt.clone() * 0.0);
    println!("warping loss: true {true_loss:.4}, +3 px {shifted:.4}, zero {zero:.4}");
    assert!(true_loss < 0.05, "true disparity loss {true_loss}");
    assert!(shifted > 3.0 * true_loss && zero > 3.0 * true_loss);
}

struct GradCheck<'a> {
    grads: &'a GradientsParams,
    checked: usize,
    bad: Vec<String>,
}

impl ModuleVisitor for GradCheck<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.val().is_require_grad() {
            return;
        }
        self.checked += 1;
        match self.grads.get::<D>(param.id) {
            Some(g) => {
                let v = values(g);
                if !v.iter().all(|x| x.is_finite()) || v.iter().all(|&x| x == 0.0) {
                    self.bad
                        .push(format!("{:?} {:?}", param.id, param.val().dims()));
                }
            }
            None => self.bad.push(format!("{:?} (no gradient)", param.id)),
        }
    }
}

#[test]
fn after_one_step_every_trainable_parameter_has_a_finite_nonzero_gradient() {
    for loss in ["supervised", "self_supervised"] {
        let cfg = tiny(&format!("[loss]\nkind = \"{loss}\""));
        let dir = tempfile::tempdir().unwrap();
        let t = Trainer::new(cfg, dir.path(), false).unwrap();
        let (value, grads) = t.gradients().unwrap();
        assert!(value.is_finite() && value > 0.0, "{loss}: loss {value}");
        let mut v = GradCheck {
            grads: &grads,
            checked: 0,
            bad: vec![],
        };
        t.model.visit(&mut v);
        println!("{loss}: {} trainable tensors checked", v.checked);
        // 259 network tensors (convolutions, BN gamma/beta) + h, w, v, b of f^s.
        assert_eq!(v.checked, 263, "{loss}: trainable tensors");
        assert!(
            v.bad.is_empty(),
            "{loss}: parameters without a usable gradient: {:?}",
            v.bad
        );
    }
}

#[test]
fn an_interrupted_and_resumed_run_ends_with_the_same_weights() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut straight = Trainer::new(tiny(""), a.path(), false).unwrap();
    straight.run(&AtomicBool::new(false), |_| {}).unwrap();

    // Ctrl-C after the first step: the run saves a checkpoint and returns.
    let mut first = Trainer::new(tiny(""), b.path(), false).unwrap();
    first.run(&AtomicBool::new(true), |_| {}).unwrap();
    assert_eq!(first.step, 1);
    assert!(b
        .path()
        .join("checkpoints/step_00000001/model.bpk")
        .is_file());
    let at_stop = weights_of(&first);
    drop(first);
    let mut resumed = Trainer::new(tiny(""), b.path(), true).unwrap();
    assert_eq!(resumed.step, 1);
    for ((n, a), (_, b)) in at_stop.iter().zip(&weights_of(&resumed)) {
        let m = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(
            m == 0.0,
            "{n} differs by {m} right after loading the checkpoint"
        );
    }
    resumed.run(&AtomicBool::new(false), |_| {}).unwrap();
    assert_eq!(resumed.step, 4);

    let (wa, wb) = (weights_of(&straight), weights_of(&resumed));
    assert_eq!(wa.len(), wb.len());
    let mut max = 0f32;
    for ((na, va), (nb, vb)) in wa.iter().zip(&wb) {
        assert_eq!(na, nb);
        let mut m = 0f32;
        for (x, y) in va.iter().zip(vb) {
            m = m.max((x - y).abs());
        }
        if m > 1e-5 {
            println!("differs: {na} by {m}");
        }
        max = max.max(m);
    }
    println!("resume: max |weight difference| {max:e}");
    assert!(max <= 1e-5, "resumed weights differ by {max}");
    // The network part of a training checkpoint loads as `--weights model.bpk`.
    let bpk = b.path().join("checkpoints/step_00000004/model.bpk");
    let cfg = tiny("");
    let sm = guided_stereo::StereoModel::load(
        &cfg.model.config(),
        guided_stereo::WeightsSource::File(&bpk),
        &Device::flex(),
    )
    .unwrap();
    let loaded: Vec<(String, Vec<f32>)> = sm
        .net
        .collect(None, Some(Box::new(BurnToPyTorchAdapter)), true)
        .into_iter()
        .map(|p| {
            let b = p.to_bytes().unwrap();
            (
                p.name.clone(),
                b.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            )
        })
        .collect();
    for (name, v) in &loaded {
        let (_, w) = wb
            .iter()
            .find(|(n, _)| n == &format!("net.{name}"))
            .unwrap();
        assert!(v == w, "{name} differs after loading model.bpk");
    }
    // A later stage of a recipe starts from it: `init = ".../model.bpk"`.
    let mut stage2 = tiny("");
    stage2.model.init = guided_stereo::train::InitWeights::Weights(bpk.clone());
    let c = tempfile::tempdir().unwrap();
    let w2 = weights_of(&Trainer::new(stage2, c.path(), false).unwrap());
    for (name, v) in &loaded {
        let (_, w) = w2
            .iter()
            .find(|(n, _)| n == &format!("net.{name}"))
            .unwrap();
        assert!(v == w, "{name}: stage 2 does not start from model.bpk");
    }
    // The log has one line per step, none repeated.
    let log = std::fs::read_to_string(b.path().join("metrics.jsonl")).unwrap();
    assert_eq!(log.lines().filter(|l| l.contains("\"train\"")).count(), 4);
}

#[test]
fn frozen_batch_norm_and_frozen_parts_keep_their_statistics() {
    use guided_stereo::train::{BatchNormMode, FrozenPart};
    let run = |bn: BatchNormMode, freeze: &[FrozenPart]| {
        let mut cfg = tiny("");
        cfg.steps = 2;
        // Pre-trained statistics: a random network normalised by its initial running
        // statistics (mean 0, variance 1) saturates the softmax and has zero gradients.
        cfg.model.init = "kitti2015".into();
        cfg.model.batch_norm = bn;
        cfg.model.freeze = freeze.to_vec();
        let dir = tempfile::tempdir().unwrap();
        let mut t = Trainer::new(cfg, dir.path(), false).unwrap();
        let before = weights_of(&t);
        t.run(&AtomicBool::new(false), |_| {}).unwrap();
        let after = weights_of(&t);
        // Names of the tensors that changed.
        before
            .into_iter()
            .zip(after)
            .filter(|((_, a), (_, b))| a != b)
            .map(|((n, _), _)| n)
            .collect::<Vec<_>>()
    };
    let stats = |n: &String| n.contains("running_");
    let feature = |n: &String| n.contains("feature_extraction");
    // Batch statistics (the default) move the running statistics everywhere.
    let moved = run(BatchNormMode::Train, &[]);
    assert!(moved.iter().any(|n| stats(n) && feature(n)), "{moved:?}");
    assert!(moved.iter().any(|n| stats(n) && !feature(n)), "{moved:?}");
    // Frozen BN: no running statistic moves, but BN's affine parameters still train.
    let moved = run(BatchNormMode::Frozen, &[]);
    assert!(!moved.iter().any(stats), "{moved:?}");
    assert!(moved
        .iter()
        .any(|n| n.ends_with("bn.weight") || n.ends_with(".1.weight")));
    assert!(moved.iter().any(feature), "the feature extractor trains");
    // A frozen part changes in no way, statistics included; the rest trains.
    let moved = run(BatchNormMode::Train, &[FrozenPart::FeatureExtraction]);
    assert!(!moved.iter().any(feature), "{moved:?}");
    assert!(moved.iter().any(|n| stats(n) && !feature(n)), "{moved:?}");
}

#[test]
fn an_exported_guided_checkpoint_carries_its_trained_guidance() {
    use guided_stereo::guidance::{GuidanceConfig, GuidanceMode};
    let mut cfg = tiny("");
    cfg.steps = 1;
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(cfg.clone(), dir.path(), false).unwrap();
    t.run(&AtomicBool::new(false), |_| {}).unwrap();
    // h, w, v, b are learnable in `tiny`: the export records their trained values.
    let layer = t.model.guidance.valid();
    let trained = |p: &Param<Tensor<1>>| p.val().into_scalar::<f32>() as f64;
    assert_ne!(trained(&layer.h), 5.0, "h did not train");
    let step = dir.path().join("checkpoints/step_00000001");
    let (a, b) = (
        dir.path().join("a.safetensors"),
        dir.path().join("b.safetensors"),
    );
    let g = guided_stereo::train::export_checkpoint(&step, &a)
        .unwrap()
        .unwrap();
    guided_stereo::train::export_checkpoint(&step, &b).unwrap();
    assert_eq!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        "export is deterministic"
    );
    assert_eq!(g.mode, GuidanceMode::Fs);
    assert!(!g.learnable);
    for (v, p) in [
        (g.h, &layer.h),
        (g.w, &layer.w),
        (g.v, &layer.v),
        (g.b, &layer.b),
    ] {
        assert_eq!(v, Some(trained(p)));
    }
    let model = guided_stereo::StereoModel::load(
        &cfg.model.config(),
        guided_stereo::WeightsSource::File(&a),
        &Device::flex(),
    )
    .unwrap();
    assert_eq!(
        model.trained_guidance.as_ref().map(|g| g.mode),
        Some(GuidanceMode::Fs)
    );
    // Unset parameters of the same mode take the trained values; explicit ones win;
    // another mode keeps the paper's defaults.
    let r = model.resolve_guidance(
        GuidanceConfig::new()
            .with_mode(GuidanceMode::Fs)
            .with_b(Some(0.5)),
    );
    assert_eq!((r.h, r.w, r.v, r.b), (g.h, g.w, g.v, Some(0.5)));
    let r = model.resolve_guidance(GuidanceConfig::new().with_mode(GuidanceMode::Gsm));
    assert_eq!((r.h, r.k), (None, None));
    // The official weights record no guidance.
    let official = guided_stereo::StereoModel::kitti2015(&Device::flex()).unwrap();
    assert!(official.trained_guidance.is_none());
    // Broken metadata is an error naming the file.
    let mut bytes = std::fs::read(&a).unwrap();
    // The mode inside the escaped JSON: `\"fs\"` becomes `\"zz\"`.
    let at = bytes.windows(4).position(|w| w == b"\"fs\\").unwrap();
    bytes[at + 1..at + 3].copy_from_slice(b"zz");
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, &bytes).unwrap();
    let e = guided_stereo::StereoModel::load(
        &cfg.model.config(),
        guided_stereo::WeightsSource::File(&bad),
        &Device::flex(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("bad.safetensors") && e.contains("guided_stereo.guidance"),
        "{e}"
    );
}

#[test]
fn config_errors_name_the_field() {
    let base = "name = \"x\"\nsteps = 1\n[model]\nspp_pools = [16, 8, 4, 2]\n[data]\ntrain = { kind = \"synthetic\", width = 64, height = 64, min_disp = 1.0, max_disp = 9.0, layers = 1, count = 1 }\ncrop = [64, 64]\n";
    let err = |text: &str| {
        TrainConfig::from_toml(text, Path::new("bad.toml"))
            .unwrap_err()
            .to_string()
    };
    let e = err(&base.replace("steps = 1", "stpes = 1"));
    assert!(e.contains("bad.toml") && e.contains("stpes"), "{e}");
    let e = err(&base.replace("[model]", "[model]\nmax_disp = \"many\""));
    assert!(e.contains("max_disp"), "{e}");
    let e = err(&base.replace("[model]", "[model]\nmax_disp = 190"));
    assert!(e.contains("max_disp") && e.contains("190"), "{e}");
    let e = err(&base.replace("crop = [64, 64]", "crop = [60, 64]"));
    assert!(e.contains("data.crop"), "{e}");
    let e = err(&base.replace("kind = \"synthetic\"", "kind = \"kitty\""));
    assert!(e.contains("kitty"), "{e}");
    let e = err(&base.replace("[model]", "[model]\nfreeze = [\"head\"]"));
    assert!(
        e.contains("freeze") && e.contains("head") && e.contains("feature_extraction"),
        "{e}"
    );
    // `[model] init` takes every name `--weights` takes.
    let guided = TrainConfig::from_toml(
        &base.replace("[model]", "[model]\ninit = \"guided\""),
        Path::new("ok.toml"),
    )
    .unwrap();
    assert_eq!(
        guided.model.init,
        guided_stereo::train::InitWeights::Weights("guided".into())
    );
    // A dataset folder that is not there is named.
    let cfg = TrainConfig::from_toml(
        &base.replace(
            "{ kind = \"synthetic\", width = 64, height = 64, min_disp = 1.0, max_disp = 9.0, layers = 1, count = 1 }",
            "{ kind = \"kitti2015\", root = \"/nonexistent/kitti\" }",
        ),
        Path::new("k.toml"),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let e = Trainer::new(cfg, dir.path(), false)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("/nonexistent/kitti/training/image_2") && e.contains("not found"),
        "{e}"
    );
}

#[test]
fn every_shipped_config_parses() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            TrainConfig::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            n += 1;
        }
    }
    assert!(n >= 7, "only {n} configs");
}

#[test]
fn training_with_the_hint_prior_noise_and_lidar_hints_steps_and_records_the_prior() {
    // The prior before the soft-argmin acts in the training forward (its gradient reaches the
    // network through the posterior), hints come noisy, with outliers and as scan lines, and
    // the export records the prior so that inference uses it by default.
    let cfg = tiny("");
    let mut cfg = cfg;
    cfg.steps = 2;
    cfg.guidance.layer.mode = guided_stereo::guidance::GuidanceMode::None;
    cfg.guidance.layer.learnable = false;
    cfg.guidance.sampling.no_hint_fraction = 0.0;
    cfg.guidance.sampling.hint_noise = 0.3.into();
    cfg.guidance.sampling.hint_outliers = 0.05.into();
    cfg.guidance.sampling.lidar_fraction = 0.5;
    cfg.guidance.layer.prior_logit = Some(40.0);
    cfg.guidance.layer.prior_temp = Some(3.0);
    cfg.guidance.layer.prior_width = Some(0.5);
    cfg.guidance.layer.prior_wide_logit = Some(15.0);
    cfg.guidance.layer.reject = Some(3.0);
    cfg.validate().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(cfg.clone(), dir.path(), false).unwrap();
    let before = weights_of(&t);
    // The same step without the prior has another loss: the prior is in the forward.
    let (with_prior, _) = t.gradients().unwrap();
    let mut plain = cfg.clone();
    plain.guidance.layer.prior_logit = None;
    let t_plain = Trainer::new(plain, &dir.path().join("plain"), false).unwrap();
    let (without, _) = t_plain.gradients().unwrap();
    assert!(with_prior.is_finite() && without.is_finite());
    assert!(
        (with_prior - without).abs() > 1e-6,
        "the prior changes the loss: {with_prior} vs {without}"
    );
    t.run(&AtomicBool::new(false), |_| {}).unwrap();
    assert_ne!(before, weights_of(&t), "the network trained");
    let out = dir.path().join("w.safetensors");
    let g = guided_stereo::train::export_checkpoint(
        &dir.path().join("checkpoints/step_00000002"),
        &out,
    )
    .unwrap()
    .expect("a prior-only run records its guidance");
    assert_eq!(g.prior_logit, Some(40.0));
    assert_eq!(g.prior_temp, Some(3.0));
    assert_eq!(g.reject, Some(3.0));
    // Bad noise settings are errors naming the field.
    let mut bad = cfg.clone();
    bad.guidance.sampling.hint_outliers = 1.5.into();
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("hint_outliers"), "{e}");
    let mut bad = cfg;
    bad.guidance.layer.prior_temp = Some(0.0);
    let e = bad.validate().unwrap_err().to_string();
    assert!(e.contains("prior_temp"), "{e}");
}

#[test]
fn a_diverging_run_stops_naming_the_step_and_terms_and_resumes_from_the_last_good_checkpoint() {
    // Two good steps, then a step whose update is non-finite (an infinite learning rate: what
    // a non-finite gradient does to Adam), then a forward that overflows (a rate of 1e30). Each
    // must stop the run naming the step, write no checkpoint of it, and leave `--resume` to
    // continue from the last good one.
    let mut cfg = tiny("");
    cfg.guidance.layer.learnable = false;
    cfg.steps = 2;
    cfg.optim.lr = 1e-4;
    cfg.checkpoint.every = 1;
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(cfg.clone(), dir.path(), false).unwrap();
    t.run(&AtomicBool::new(false), |_| {}).unwrap();
    let good = weights_of(&t);
    let ckpts = dir.path().join("checkpoints");

    let mut bad = cfg.clone();
    bad.steps = 4;
    bad.optim.lr = f64::INFINITY;
    let mut t = Trainer::new(bad.clone(), dir.path(), true).unwrap();
    let e = t
        .run(&AtomicBool::new(false), |_| {})
        .unwrap_err()
        .to_string();
    println!("{e}");
    assert!(
        e.contains("step 3") && e.contains("non-finite") && e.contains("--resume"),
        "{e}"
    );
    assert!(
        !ckpts.join("step_00000003").exists(),
        "no checkpoint of the failed step"
    );

    bad.optim.lr = 1e30;
    let mut t = Trainer::new(bad, dir.path(), true).unwrap();
    let e = t
        .run(&AtomicBool::new(false), |_| {})
        .unwrap_err()
        .to_string();
    println!("{e}");
    // Step 3 blows the weights up (finite, saved), step 4's forward overflows: named with the
    // loss terms, and not saved.
    assert!(
        e.contains("step 4") && e.contains("head1") && e.contains("head3"),
        "{e}"
    );
    assert!(!ckpts.join("step_00000004").exists());

    // Back to step 2 (the last good one is still there: keep_last 2 kept steps 2 and 3).
    let mut sane = cfg;
    sane.steps = 4;
    std::fs::write(ckpts.join("latest"), "step_00000002").unwrap();
    let mut r = Trainer::new(sane, dir.path(), true).unwrap();
    assert_eq!(r.step, 2, "resumes from the last good checkpoint");
    assert_eq!(weights_of(&r), good);
    r.run(&AtomicBool::new(false), |_| {}).unwrap();
    assert_eq!(r.step, 4);
    for (name, v) in weights_of(&r) {
        assert!(v.iter().all(|x| x.is_finite()), "{name} is not finite");
    }
}

/// `guided-stereo train` on `cfg` in `out` (resuming when a checkpoint exists), as a child.
/// `train --config config --out out --json`, with `--resume` once `out` has a checkpoint.
fn train_command(config: &Path, out: &Path) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_guided-stereo"));
    c.args([
        "train",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    if out.join("checkpoints/latest").is_file() {
        c.arg("--resume");
    }
    c
}

fn spawn_train(config: &Path, out: &Path) -> std::process::Child {
    train_command(config, out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

/// `tiny` with `steps` and a checkpoint every step, written as a TOML file for the CLI in a
/// fresh folder: (folder, config file, config).
fn tiny_on_disk(steps: u64) -> (tempfile::TempDir, std::path::PathBuf, TrainConfig) {
    let mut cfg = tiny("");
    cfg.steps = steps;
    cfg.checkpoint.every = 1;
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("tiny.toml");
    std::fs::write(&config, toml::to_string(&cfg).unwrap()).unwrap();
    (dir, config, cfg)
}

/// The exported weights of a run's step (the export is deterministic).
fn exported(out: &Path, step: u64) -> Vec<u8> {
    let file = out.join("export.safetensors");
    guided_stereo::train::export_checkpoint(
        &out.join(format!("checkpoints/step_{step:08}")),
        &file,
    )
    .unwrap();
    std::fs::read(file).unwrap()
}

/// The metrics a run logged, without the step times (the only field that may differ between
/// an interrupted and an uninterrupted run).
fn logged(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v
        })
        .collect()
}

/// Temporary files and folders of interrupted writes in `dir` (`.tmp-*` folders, `.*.tmp`
/// files).
fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(".tmp-") || (n.starts_with('.') && n.ends_with(".tmp")))
                .collect()
        })
        .unwrap_or_default()
}

/// The run stopped dead at every crash point of `io::crash` (abort: for what reaches the
/// disk the same as SIGKILL), each at a seeded hit, in seeded order, resuming from what
/// is on disk after each stop; between them two real SIGKILLs at moments scaled to the
/// measured length of the uninterrupted run. The resumed run ends with the uninterrupted
/// run's exported weights and metrics. The crash points are reached by the run's own
/// progress, so nothing here depends on the machine's speed.
#[test]
fn stopped_at_every_crash_point_and_sigkilled_then_resumed_ends_as_an_uninterrupted_run() {
    use guided_stereo::io::crash::{CRASH_POINTS, CRASH_VAR};
    use std::os::unix::process::ExitStatusExt;
    const STEPS: u64 = 14;
    let (dir, config, mut cfg) = tiny_on_disk(STEPS);
    // A validation set and validations, so that best/ is written too.
    cfg.data.val_fraction = 0.34;
    cfg.checkpoint.validate_every = 3;
    std::fs::write(&config, toml::to_string(&cfg).unwrap()).unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let ckpts = b.join("checkpoints");
    let started = Instant::now();
    assert!(spawn_train(&config, &a).wait().unwrap().success());
    let uninterrupted = started.elapsed();
    let mut rng = guided_stereo::rng::SplitMix64(11);

    let _ = std::fs::remove_dir_all(&b);
    let mut order: Vec<&str> = CRASH_POINTS.iter().map(|(p, _)| *p).collect();
    let (mut stops, mut fresh_starts, mut kills, mut landed) = (0, 0, 0, 0);
    let mut finished = false;
    // First a stop after the first step's metrics line and before any checkpoint: the next
    // start is a fresh one in a folder that already has a metrics file. Then a real SIGKILL
    // ("sigkill"), every crash point in seeded order at a seeded hit, with a second SIGKILL
    // half-way.
    let mut plan = vec![("step.logged", 1), ("sigkill", 0)];
    for i in (1..order.len()).rev() {
        order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    for (k, &point) in order.iter().enumerate() {
        // `start` is reached once per process; the others once or more per step.
        let n = if point == "start" {
            1
        } else {
            1 + rng.next_u64() % 2
        };
        plan.push((point, n));
        if k == order.len() / 2 {
            plan.push(("sigkill", 0));
        }
    }
    for &(point, n) in &plan {
        if point == "sigkill" {
            // At 20-80 % of the uninterrupted run's measured length.
            let mut child = spawn_train(&config, &b);
            std::thread::sleep(
                uninterrupted.mul_f64(0.2 + 0.6 * (rng.next_u64() % 1000) as f64 / 1000.0),
            );
            if child.try_wait().unwrap().is_none() {
                landed += 1;
            }
            child.kill().unwrap();
            child.wait().unwrap();
            kills += 1;
            continue;
        }
        let mut again = false;
        let o = loop {
            let o = train_command(&config, &b)
                .env(CRASH_VAR, format!("{point}:{n}"))
                .output()
                .unwrap();
            if !o.status.success() {
                break o;
            }
            // The run finished before reaching the point: again from nothing (a fresh
            // run reaches every point, best/ at its first validation).
            assert!(!again, "{point}:{n} never reached by a fresh run");
            std::fs::remove_dir_all(&b).unwrap();
            (again, fresh_starts) = (true, fresh_starts + 1);
        };
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.signal(), Some(6), "{point}:{n} aborted: {err}");
        assert!(
            err.contains(&format!("crash point {point}: hit {n}, aborting")),
            "{err}"
        );
        stops += 1;
        // What the stop left on disk is what that point says.
        let latest = std::fs::read_to_string(ckpts.join("latest")).ok();
        match point {
            "checkpoint.model" | "checkpoint.optim" | "checkpoint.state" => {
                let tmp = leftovers(&ckpts);
                assert!(tmp.iter().any(|t| t.starts_with(".tmp-step_")), "{tmp:?}");
            }
            "checkpoint.best" => {
                assert!(leftovers(&ckpts).contains(&".tmp-best".to_string()));
            }
            "checkpoint.renamed" => {
                // The newest step folder exists, and `latest` names the one before.
                let mut steps: Vec<String> = std::fs::read_dir(&ckpts)
                    .unwrap()
                    .flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with("step_"))
                    .collect();
                steps.sort();
                assert_ne!(latest.as_deref(), steps.last().map(|s| s.as_str()));
            }
            "atomic.synced" => {
                let mut tmp = leftovers(&b);
                tmp.extend(leftovers(&ckpts));
                tmp.extend(
                    std::fs::read_dir(&ckpts)
                        .into_iter()
                        .flatten()
                        .flatten()
                        .filter(|e| e.file_name().to_string_lossy().starts_with(".tmp-"))
                        .flat_map(|e| leftovers(&e.path())),
                );
                assert!(tmp.iter().any(|t| t.ends_with(".tmp")), "{tmp:?}");
            }
            _ => {}
        }
        // The metrics up to the checkpoint a resume would start from are the
        // uninterrupted run's (lines after it are dropped on resume).
        let at = latest
            .as_deref()
            .map_or(0, |l| l.trim()["step_".len()..].parse::<u64>().unwrap());
        let upto = |v: Vec<serde_json::Value>| -> Vec<serde_json::Value> {
            v.into_iter()
                .filter(|l| l["step"].as_u64().unwrap() <= at)
                .collect()
        };
        if latest.is_some() {
            assert_eq!(upto(logged(&b)), upto(logged(&a)), "{point}:{n}");
        }
        finished = at == STEPS;
    }
    if !finished {
        assert!(
            spawn_train(&config, &b).wait().unwrap().success(),
            "the last resume finishes"
        );
    }
    println!(
        "{landed} of {kills} SIGKILLs before the run's end (uninterrupted {uninterrupted:?}); \
         {stops} stops at {} crash points, {fresh_starts} fresh starts, in {:?}",
        CRASH_POINTS.len(),
        started.elapsed()
    );
    assert_eq!(stops + kills, plan.len());
    for d in [&b, &ckpts] {
        assert!(leftovers(d).is_empty(), "{:?}", leftovers(d));
    }
    assert_eq!(
        exported(&a, STEPS),
        exported(&b, STEPS),
        "same weights as the uninterrupted run"
    );
    assert_eq!(
        logged(&a),
        logged(&b),
        "same metrics as the uninterrupted run"
    );
}

/// A crash point name or hit number the process does not know is refused loudly, never
/// taken as a point that was not reached.
#[test]
fn an_unknown_crash_point_is_refused() {
    let (dir, config, _) = tiny_on_disk(1);
    for bad in ["checkpoint.modle:1", "step:0", "step"] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_guided-stereo"))
            .args(["train", "--config", config.to_str().unwrap()])
            .args(["--out", dir.path().join("run").to_str().unwrap()])
            .env(guided_stereo::io::crash::CRASH_VAR, bad)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{bad}");
        assert!(
            err.contains(&format!("GUIDED_STEREO_CRASH_AT={bad}: expected NAME:N"))
                && err.contains("checkpoint.model"),
            "{err}"
        );
    }
}

#[test]
fn a_full_disk_during_a_checkpoint_write_is_an_error_and_the_previous_checkpoint_survives() {
    let (dir, config, mut cfg) = tiny_on_disk(2);
    let out = dir.path().join("run");
    assert!(spawn_train(&config, &out).wait().unwrap().success());
    let before = exported(&out, 2);
    // Step 3 with files limited to 1 MiB (RLIMIT_FSIZE; SIGXFSZ ignored so that the write
    // fails with EFBIG instead of killing the process): the checkpoint write fails.
    cfg.steps = 3;
    std::fs::write(&config, toml::to_string(&cfg).unwrap()).unwrap();
    let bin = env!("CARGO_BIN_EXE_guided-stereo");
    let o = std::process::Command::new("bash")
        .arg("-c")
        .arg(format!(
            "trap '' XFSZ; ulimit -f 1024; exec '{bin}' train --config '{}' --out '{}' --resume",
            config.display(),
            out.display()
        ))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("step_00000003") && err.contains("model.bpk"),
        "{err}"
    );
    // The previous checkpoint is intact, `latest` still names it, and it loads.
    let latest = std::fs::read_to_string(out.join("checkpoints/latest")).unwrap();
    assert_eq!(latest.trim(), "step_00000002");
    assert_eq!(exported(&out, 2), before);
    let t = Trainer::new(cfg, &out, true).unwrap();
    assert_eq!(t.step, 2);
}

/// Each checkpoint records the run's precision, and `--resume` without `--precision`
/// continues in it; a bf16 run resumed where bf16 cannot run is refused with the way out.
#[test]
fn checkpoints_record_the_precision_and_resume_continues_in_it() {
    let (dir, config, _) = tiny_on_disk(3);
    let out = dir.path().join("run");
    let run = |steps: &str, extra: &[&str], isa: Option<&str>| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_guided-stereo"));
        c.args(["train", "--config", config.to_str().unwrap()])
            .args(["--out", out.to_str().unwrap(), "--json", "--steps", steps])
            .args(extra);
        if let Some(isa) = isa {
            c.env(guided_stereo::ISA_VAR, isa);
        }
        let o = c.output().unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stderr).to_string(),
        )
    };
    let state = |step: u64| -> serde_json::Value {
        let p = out.join(format!("checkpoints/step_{step:08}/state.json"));
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let (ok, e) = run("1", &["--precision", "fp32"], None);
    assert!(ok, "{e}");
    assert_eq!(state(1)["precision"], "fp32");
    // As if step 1 had been trained on an AMX machine: resuming it where the kernels stop
    // at AVX2 names the run, its precision and the way to go on.
    let path = out.join("checkpoints/step_00000001/state.json");
    let mut s = state(1);
    s["precision"] = "bf16".into();
    std::fs::write(&path, serde_json::to_string(&s).unwrap()).unwrap();
    let (ok, e) = run("2", &["--resume"], Some("avx2"));
    assert!(
        !ok && e.contains(out.to_str().unwrap())
            && e.contains("trained in bf16")
            && e.contains("--precision fp32"),
        "{e}"
    );
    if guided_stereo::Isa::detect().has_amx() {
        // Here it continues in bf16 and says so.
        let (ok, e) = run("2", &["--resume"], None);
        assert!(ok && e.contains("precision: bf16 (recorded"), "{e}");
        assert_eq!(state(2)["precision"], "bf16");
    } else {
        guided_stereo::test_skipped(
            "this CPU has no AMX: a bf16 run resumed in bf16 is not checked (only the refusal)",
        );
    }
    // An explicit --precision wins over the record.
    let (ok, e) = run("3", &["--resume", "--precision", "fp32"], Some("avx2"));
    assert!(ok, "{e}");
    assert_eq!(state(3)["precision"], "fp32");
    // `auto` for training is bf16 only with AMX (AVX512-BF16 alone measured no faster for
    // training even where it is for inference), and the run records what it picked.
    use guided_stereo::{Isa, Precision, Workload};
    let fresh = dir.path().join("auto");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_guided-stereo"))
        .args(["train", "--config", config.to_str().unwrap()])
        .args([
            "--out",
            fresh.to_str().unwrap(),
            "--steps",
            "1",
            "--precision",
            "auto",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    let want = if Isa::current() == Isa::Amx {
        "bf16"
    } else {
        "fp32"
    };
    assert_eq!(Precision::auto_for(Workload::Training).name(), want);
    assert!(e.contains(&format!("precision: {want} (auto")), "{e}");
    let s: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fresh.join("checkpoints/step_00000001/state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(s["precision"], want);
}
