//! Training: supervised fine-tuning and self-supervised warping-loss training, with or
//! without guidance inside the cost volume (SPEC §3).
//!
//! A run folder holds `config.toml` (the config as run), `metrics.jsonl` (one line per step
//! and per validation), `checkpoints/step_NNNNNNNN/` (model, optimiser state and
//! `state.json`, each written into a temporary folder that is renamed when complete),
//! `checkpoints/latest`, `checkpoints/best/` and `curves.png`. Every random choice is a pure
//! function of `(seed, step, slot)`, so `--resume` continues exactly where a run stopped.
//! Crash points (`crate::io::crash`) mark the moments of a step and of a checkpoint write at
//! which the durability tests stop the process.

pub mod config;
pub mod loss;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::store::{BurnpackStore, ModuleSnapshot};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use config::{BatchNormMode, FrozenPart, InitWeights, LossKind, TrainConfig};

use crate::data::{photometric, random_crop, sample_rng, Dataset, Sample};
use crate::device::Backend;
use crate::error::{Error, Result};
use crate::eval::metrics::{evaluate, Metrics};
use crate::guidance::patterns::{valid_range, HintNoise, HintPattern, HintRegion};
use crate::guidance::{
    CheckedGuidance, GuidanceConfig, GuidanceInputs, HintPrior, QuarterFields, SparseHints,
};
use crate::inference::{image_tensor, raw_tensor, WeightsSource};
use crate::io::atomic::{tmp_path, write_atomic};
use crate::io::crash::crash_point;
use crate::io::disparity::Disparity;
use crate::io::image::Padding;
use crate::kernels::cpu::Precision;
use crate::net::psmnet::GuidedPsmNet;
use crate::net::weights;
use crate::rng::unit;
use crate::train::loss::{self_supervised_terms, sum_terms, supervised_terms};

/// One training sample with its hints, 1/4 fields and hint prior.
type TrainItem = (Sample, SparseHints, QuarterFields, Option<HintPrior>);

/// A prepared batch.
struct Batch {
    left: Tensor<4>,
    right: Tensor<4>,
    left_raw: Tensor<4>,
    right_raw: Tensor<4>,
    gt: Tensor<3>,
    hints: Tensor<3>,
    fields: Vec<QuarterFields>,
    /// The hint prior of the batch (None when off or no sample is guided).
    prior: Option<std::sync::Arc<HintPrior>>,
}

/// What a line of `metrics.jsonl` records (written `"train"` / `"val"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepKind {
    /// An optimiser step: its loss, learning rate and time.
    Train,
    /// A validation pass: its metrics with and without guidance.
    Val,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepLog {
    /// A training step or a validation.
    pub kind: StepKind,
    /// Optimiser step (1-based after the update).
    pub step: u64,
    /// Training loss of the step.
    #[serde(default)]
    pub loss: Option<f64>,
    /// Learning rate used.
    #[serde(default)]
    pub lr: Option<f64>,
    /// Seconds of the step.
    #[serde(default)]
    pub seconds: Option<f64>,
    /// Validation metrics without guidance.
    #[serde(default)]
    pub val_unguided: Option<Metrics>,
    /// Validation metrics with the run's guidance.
    #[serde(default)]
    pub val_guided: Option<Metrics>,
}

/// `state.json` of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Steps done.
    pub step: u64,
    /// Best validation EPE so far (guided when the run has guidance).
    pub best_epe: Option<f64>,
    /// The run's config.
    pub config: TrainConfig,
    /// The convolution precision the run trained with (`fp32`, `bf16`), so that `--resume`
    /// continues in it; absent in checkpoints of earlier versions (they trained in fp32).
    #[serde(default)]
    pub precision: Option<String>,
}

/// A training run in progress.
pub struct Trainer {
    /// The config.
    pub cfg: TrainConfig,
    /// Output folder.
    pub out: PathBuf,
    /// Model (on the autodiff device).
    pub model: GuidedPsmNet,
    optim: ModuleOptimizer,
    /// Steps done.
    pub step: u64,
    best_epe: Option<f64>,
    device: Device,
    plain: Device,
    train: Dataset,
    train_idx: Vec<usize>,
    val: Dataset,
    val_idx: Vec<usize>,
    gcfg: GuidanceConfig,
    recorded_precision: Option<Precision>,
}

fn err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::bad_file(path, e.to_string())
}

/// Loads a checkpoint's `model.bpk` into `model`; every tensor must fit.
fn load_model_bpk(model: &mut GuidedPsmNet, bpk: &Path) -> Result<()> {
    let mut store = BurnpackStore::from_file(bpk);
    let res = model.load_from(&mut store).map_err(|e| err(bpk, e))?;
    if !res.missing.is_empty() || !res.errors.is_empty() || !res.unused.is_empty() {
        return Err(err(
            bpk,
            format!("checkpoint does not fit the model: {res}"),
        ));
    }
    Ok(())
}

/// Writes the network for inference; with guidance in `gcfg`, the file records the guidance
/// with the layer's current parameter values.
fn write_inference_weights(
    model: &GuidedPsmNet,
    gcfg: &GuidanceConfig,
    path: &Path,
) -> Result<Option<GuidanceConfig>> {
    let net = model.net.valid();
    if gcfg.mode == crate::guidance::GuidanceMode::None && !gcfg.prior_params().active() {
        weights::save_safetensors(&net, path)?;
        return Ok(None);
    }
    let g = model.guidance.valid().trained_config(gcfg);
    weights::save_guided_safetensors(&net, &g, path)?;
    Ok(Some(g))
}

/// Exports the checkpoint in `step_dir` (a `step_N` or `best` folder of a run: `model.bpk`
/// and `state.json`) as inference weights at `output` ([`Trainer::export`]); returns the
/// guidance recorded, if any.
pub fn export_checkpoint(step_dir: &Path, output: &Path) -> Result<Option<GuidanceConfig>> {
    let state_path = step_dir.join("state.json");
    let text = std::fs::read_to_string(&state_path).map_err(|e| Error::io(&state_path, e))?;
    let state: CheckpointState = serde_json::from_str(&text).map_err(|e| err(&state_path, e))?;
    let cfg = state.config;
    let device = Backend::Flex.device()?;
    let mut model = GuidedPsmNet {
        net: cfg.model.config().init(&device)?,
        guidance: cfg.guidance.layer.init(&device)?,
    };
    let bpk = step_dir.join("model.bpk");
    if !bpk.is_file() {
        return Err(Error::bad_file(
            step_dir,
            "no model.bpk in this checkpoint folder",
        ));
    }
    load_model_bpk(&mut model, &bpk)?;
    write_inference_weights(&model, &cfg.guidance.layer, output)
}

/// Builds the model of a config (initial weights loaded, frozen parts frozen). A random
/// initialisation is seeded with the run's seed, so it is reproducible.
pub(crate) fn build_model(cfg: &TrainConfig, device: &Device) -> Result<GuidedPsmNet> {
    let net = cfg.model.config().init(device)?;
    let net = match &cfg.model.init {
        InitWeights::Random => net.reinit_seeded(cfg.seed),
        // Another run's `model.bpk` too (a later stage of a recipe starts from an earlier one).
        InitWeights::Weights(name) => WeightsSource::from_name(name).load_into(net, device)?.0,
    };
    let mut model = GuidedPsmNet {
        net,
        guidance: cfg.guidance.layer.init(device)?,
    };
    if cfg.model.batch_norm == config::BatchNormMode::Frozen {
        model.net = model.net.freeze_batch_norm();
    }
    // `freeze` (not `no_grad`): a frozen part must also stop its BatchNorm from using batch
    // statistics and rewriting its running statistics.
    for part in &cfg.model.freeze {
        match part {
            FrozenPart::FeatureExtraction => {
                model.net.feature_extraction = model.net.feature_extraction.freeze()
            }
            FrozenPart::Aggregation => model.net.aggregation = model.net.aggregation.freeze(),
            FrozenPart::Guidance => model.guidance = model.guidance.freeze(),
        }
    }
    Ok(model)
}

/// The training and validation datasets of `cfg` with the indices each uses (the
/// validation set, or a split of the training set); an error when no training sample is
/// left.
fn open_datasets(cfg: &TrainConfig) -> Result<(Dataset, Vec<usize>, Dataset, Vec<usize>)> {
    let train = cfg.data.train.open()?;
    let (train_idx, val, val_idx) = match &cfg.data.val {
        Some(v) => {
            let val = v.open()?;
            let n = val.len();
            ((0..train.len()).collect(), val, (0..n).collect())
        }
        None => {
            let (t, v) = train.split(cfg.data.val_fraction);
            (t, train.clone(), v)
        }
    };
    if train_idx.is_empty() {
        return Err(Error::invalid(
            "data.train",
            "no training samples left after the split",
        ));
    }
    Ok((train, train_idx, val, val_idx))
}

/// Removes what a killed process left behind in the run folder `out`: temporary folders of
/// checkpoint writes and the temporary files of the run's atomic writes, incomplete by
/// construction (a checkpoint or a file exists only once renamed). Only those names: the
/// run folder may hold the user's own files.
fn remove_interrupted_writes(out: &Path) {
    for e in std::fs::read_dir(out.join("checkpoints"))
        .into_iter()
        .flatten()
        .flatten()
    {
        if e.file_name().to_string_lossy().starts_with(".tmp-") {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    for f in [
        "config.toml",
        "metrics.jsonl",
        "curves.png",
        "checkpoints/latest",
    ] {
        let _ = std::fs::remove_file(tmp_path(&out.join(f)));
    }
}

/// The state of the checkpoint `latest` names: the model loaded into `model`, the optimizer,
/// the step, the best validation EPE and the precision it recorded; the metrics log cut
/// back to that step. Refused when the checkpoint was made with another config (only
/// `steps` and `[optim]` may change).
fn resume_from(
    out: &Path,
    latest: &Path,
    cfg: &TrainConfig,
    model: &mut GuidedPsmNet,
    optim: ModuleOptimizer,
) -> Result<(ModuleOptimizer, u64, Option<f64>, Option<Precision>)> {
    let name = std::fs::read_to_string(latest).map_err(|e| Error::io(latest, e))?;
    let dir = out.join("checkpoints").join(name.trim());
    let state: CheckpointState = serde_json::from_str(
        &std::fs::read_to_string(dir.join("state.json")).map_err(|e| Error::io(&dir, e))?,
    )
    .map_err(|e| err(&dir.join("state.json"), e))?;
    // `steps` and `[optim]` may change on resume (a longer run; a lower rate after a
    // divergence), nothing else.
    let mut cfg_check = state.config.clone();
    cfg_check.steps = cfg.steps;
    cfg_check.optim = cfg.optim.clone();
    if cfg_check != *cfg {
        return Err(Error::bad_file(
                &dir,
                "the checkpoint was made with a different config (only `steps` and `[optim]` may change on resume)",
            ));
    }
    load_model_bpk(model, &dir.join("model.bpk"))?;
    let optim = optim
        .load(dir.join("optim.bpk"))
        .map_err(|e| err(&dir.join("optim.bpk"), format!("{e:?}")))?;
    let precision = match state.precision.as_deref() {
        None => None,
        Some(p) => Some(
            p.parse::<Precision>()
                .map_err(|e| err(&dir.join("state.json"), format!("precision '{p}': {e}")))?,
        ),
    };
    truncate_metrics(&out.join("metrics.jsonl"), Some(state.step))?;
    Ok((optim, state.step, state.best_epe, precision))
}

impl Trainer {
    /// Starts a run in `out`, or resumes the latest checkpoint there when `resume`.
    pub fn new(cfg: TrainConfig, out: &Path, resume: bool) -> Result<Self> {
        cfg.validate()?;
        // Memory before anything is read or written (`crate::inference::memory`).
        if let Some(available) = crate::inference::memory::available_mib() {
            crate::inference::memory::check_training(
                cfg.data.crop,
                cfg.model.max_disp,
                cfg.data.batch_size,
                available,
            )?;
        }

        let plain = cfg.backend.device()?;
        let device = plain.clone().autodiff();
        let (train, train_idx, val, val_idx) = open_datasets(&cfg)?;
        std::fs::create_dir_all(out.join("checkpoints")).map_err(|e| Error::io(out, e))?;
        let mut model = build_model(&cfg, &device)?;
        let adam = AdamConfig::new()
            .with_beta_1(cfg.optim.beta1)
            .with_beta_2(cfg.optim.beta2);
        let mut optim = adam.init();
        let (mut step, mut best_epe, mut recorded_precision) = (0, None, None);
        let latest = out.join("checkpoints/latest");
        remove_interrupted_writes(out);
        crash_point("start");
        if resume && latest.is_file() {
            (optim, step, best_epe, recorded_precision) =
                resume_from(out, &latest, &cfg, &mut model, optim)?;
        } else if resume {
            return Err(Error::bad_file(
                &latest,
                "--resume: no checkpoint to resume from",
            ));
        } else if latest.is_file() {
            return Err(Error::bad_file(
                out,
                "this run folder already has checkpoints: pass --resume to continue, or choose another --out",
            ));
        } else {
            // A fresh start: lines a start that died before its first checkpoint logged
            // belong to no checkpoint, and would repeat the ones this run logs.
            truncate_metrics(&out.join("metrics.jsonl"), None)?;
        }
        let text =
            toml::to_string_pretty(&cfg).map_err(|e| Error::invalid("config", e.to_string()))?;
        write_atomic(&out.join("config.toml"), text.as_bytes())?;
        let gcfg = cfg.guidance.layer.clone();
        Ok(Self {
            cfg,
            out: out.to_path_buf(),
            model,
            optim,
            step,
            best_epe,
            device,
            plain,
            train,
            train_idx,
            val,
            val_idx,
            gcfg,
            recorded_precision,
        })
    }

    /// The precision the resumed checkpoint recorded (`None` for a new run or a checkpoint
    /// of an earlier version).
    pub fn recorded_precision(&self) -> Option<Precision> {
        self.recorded_precision
    }

    /// Loads, crops and augments one sample for `(step, micro, slot)` and draws its hints.
    fn sample(&self, step: u64, micro: u64, slot: u64) -> Result<TrainItem> {
        let cfg = &self.cfg;
        let mut rng = sample_rng(cfg.seed, step * cfg.data.accumulation as u64 + micro, slot);
        let idx = self.train_idx[(rng.next_u64() % self.train_idx.len() as u64) as usize];
        let full = self.train.get(idx)?;
        let [h, w] = cfg.data.crop;
        let mut s = random_crop(&full, h, w, &mut rng)?;
        photometric(&mut s, cfg.data.photometric, &mut rng);
        let hints = self.hints_for(&s, &mut rng)?;
        // A hint at or beyond max_disp cannot be represented in the volume: an error naming
        // the sample (its hint file) and the pixel, as for `infer --hints`, not a silent drop.
        let checked = CheckedGuidance::check(&s.left, &hints, &self.gcfg, self.cfg.model.max_disp)
            .map_err(|e| Error::invalid(format!("sample {}", s.name), e.to_string()))?;
        let GuidanceInputs { fields, prior } =
            checked.inputs(&s.left, Padding { top: 0, right: 0 })?;
        Ok((s, checked.hints.into_owned(), fields, prior))
    }

    fn hints_for(&self, s: &Sample, rng: &mut crate::rng::SplitMix64) -> Result<SparseHints> {
        let [lo, hi] = self.cfg.guidance.sampling.hint_density;
        let density = lo + (hi - lo) * unit(rng);
        let seed = rng.next_u64();
        if unit(rng) < self.cfg.guidance.sampling.no_hint_fraction {
            return Ok(SparseHints::empty(s.left.width, s.left.height));
        }
        let g = &self.cfg.guidance;
        let lidar = unit(rng) < g.sampling.lidar_fraction;
        let beams = 16 + (rng.next_u64() % 49) as usize;
        let mut hints = match (&s.hints, &s.gt) {
            (Some(h), _) => h.clone(),
            (None, Some(gt)) if lidar => HintPattern::Lidar { beams }.sample(gt, density, seed)?,
            (None, Some(gt)) => SparseHints::sample_from_gt(gt, density, seed)?,
            (None, None) => SparseHints::empty(s.left.width, s.left.height),
        };
        // Drawn only when asked for, so that recipes without it keep their hints.
        if g.sampling.partial_fraction > 0.0 && unit(rng) < g.sampling.partial_fraction {
            let from = 0.2 + 0.5 * unit(rng);
            hints = HintRegion::Rows { from, to: 1.0 }.apply(&hints);
        }
        if g.sampling.dropout_fraction > 0.0 && unit(rng) < g.sampling.dropout_fraction {
            let holes = HintRegion::Holes {
                count: 1 + (rng.next_u64() % 12) as u32,
                radius: 0.03 + 0.15 * unit(rng),
                seed: rng.next_u64(),
            };
            hints = holes.apply(&hints);
        }
        // Drawn from the hints' own seed, so that the draws above stay those of the recipes
        // written before ranges existed.
        let mut noise_rng = crate::rng::SplitMix64(seed ^ 0x0072_616e_6765);
        let noise = HintNoise {
            sigma: g.sampling.hint_noise.draw(&mut noise_rng),
            outliers: g.sampling.hint_outliers.draw(&mut noise_rng),
        };
        if !noise.is_clean() {
            let range =
                s.gt.as_ref()
                    .map_or((0.25, self.cfg.model.max_disp as f32 - 1.0), valid_range);
            hints = noise.apply(
                &hints,
                range,
                self.cfg.model.max_disp,
                seed ^ 0x006e_6f69_7365,
            )?;
        }
        Ok(hints)
    }

    fn batch(&self, step: u64, micro: u64) -> Result<Batch> {
        let bs = self.cfg.data.batch_size;
        let items: Vec<Result<TrainItem>> = (0..bs as u64)
            .into_par_iter()
            .map(|slot| self.sample(step, micro, slot))
            .collect();
        let items = items.into_iter().collect::<Result<Vec<_>>>()?;
        let d = &self.device;
        let pad = Padding { top: 0, right: 0 };
        let [h, w] = self.cfg.data.crop;
        let plane = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [1, h, w]), d);
        let (mut l, mut r, mut lr, mut rr, mut g, mut hs, mut qs, mut ps) = (
            vec![],
            vec![],
            vec![],
            vec![],
            vec![],
            vec![],
            vec![],
            vec![],
        );
        for (s, hints, q, p) in items {
            // Supervised: every sample needs ground truth (checked per sample, named).
            if self.cfg.loss.kind == LossKind::Supervised
                && !s
                    .gt
                    .as_ref()
                    .is_some_and(|g| g.data.iter().any(|&v| Disparity::is_valid(v)))
            {
                return Err(Error::invalid(
                    "loss.kind",
                    format!(
                        "supervised training needs ground truth in every sample, and {} has none \
                         (give it a gt, or use kind = \"self_supervised\")",
                        s.name
                    ),
                ));
            }
            ps.push(p);
            l.push(image_tensor(&s.left, pad, d));
            r.push(image_tensor(&s.right, pad, d));
            lr.push(raw_tensor(&s.left, d));
            rr.push(raw_tensor(&s.right, d));
            let gt =
                s.gt.as_ref()
                    .map(|g| {
                        g.data
                            .iter()
                            .map(|&v| if Disparity::is_valid(v) { v } else { 0.0 })
                            .collect()
                    })
                    .unwrap_or_else(|| vec![0.0; h * w]);
            g.push(plane(gt));
            hs.push(plane(hints.data));
            qs.push(q);
        }
        Ok(Batch {
            left: Tensor::cat(l, 0),
            right: Tensor::cat(r, 0),
            left_raw: Tensor::cat(lr, 0),
            right_raw: Tensor::cat(rr, 0),
            gt: Tensor::cat(g, 0),
            hints: Tensor::cat(hs, 0),
            fields: qs,
            prior: HintPrior::stack(ps, h, w).map(std::sync::Arc::new),
        })
    }

    /// The loss terms of one batch by name (differentiable; the loss is their sum).
    fn loss(&self, b: Batch) -> Result<Vec<(String, Tensor<1>)>> {
        let m = &self.model;
        let band = m.net.full_band();
        let hook = m.guidance.volume_hook(&b.fields, band, &self.device);
        let preds = m
            .net
            .forward_guided(b.left, b.right, true, hook, b.prior, band);
        Ok(match self.cfg.loss.kind {
            LossKind::Supervised => supervised_terms(&preds, b.gt, m.net.max_disp),
            LossKind::SelfSupervised => self_supervised_terms(
                b.left_raw,
                b.right_raw,
                preds.last().expect("a prediction").clone(),
                Some(b.hints),
                &self.cfg.loss.self_supervised,
            ),
        })
    }

    /// Loss and (accumulated) gradients of the next step, without updating the model.
    pub fn gradients(&self) -> Result<(f64, GradientsParams)> {
        let acc = self.cfg.data.accumulation;
        let mut accum = GradientsAccumulator::<GuidedPsmNet>::new();
        let mut total = 0.0;
        for micro in 0..acc as u64 {
            let batch = self.batch(self.step, micro)?;
            let terms = self.loss(batch)?;
            let loss = sum_terms(terms.clone()).div_scalar(acc as f32);
            let value = loss.clone().into_scalar::<f32>() as f64;
            if !value.is_finite() {
                // Divergence: stop before the backward, name the step and the terms.
                let list: Vec<String> = terms
                    .into_iter()
                    .map(|(n, t)| format!("{n} {}", t.into_scalar::<f32>() as f64 / acc as f64))
                    .collect();
                return Err(self.diverged(format!(
                    "the loss is {value} ({}{})",
                    list.join(", "),
                    if acc > 1 {
                        format!(", micro-batch {}", micro + 1)
                    } else {
                        String::new()
                    }
                )));
            }
            total += value;
            let grads = GradientsParams::from_grads(loss.backward(), &self.model);
            accum.accumulate(&self.model, grads);
        }
        Ok((total, accum.grads()))
    }

    /// The error of a diverged step: what happened, that nothing was written, how to go on.
    fn diverged(&self, what: String) -> Error {
        Error::invalid(
            "training",
            format!(
                "step {}: {what}; the step is not taken and no checkpoint is written: \
                 `train --resume` continues from the last checkpoint in {} (lower optim.lr \
                 if it happens again)",
                self.step + 1,
                self.out.join("checkpoints").display()
            ),
        )
    }

    /// One optimiser step (with gradient accumulation); returns its log line.
    pub fn step_once(&mut self) -> Result<StepLog> {
        let t = Instant::now();
        let (total, grads) = self.gradients()?;
        crash_point("step");
        let lr = self.cfg.optim.lr_at(self.step);
        // Module clones share their tensors; the step returns the updated module.
        let mut model = self.optim.step(lr, self.model.clone(), grads);
        // Projected step: guidance parameters back into their valid range.
        model.guidance = model.guidance.constrained();
        // A non-finite gradient shows as non-finite weights: never kept, never saved.
        if let Some(name) = first_non_finite(&model) {
            return Err(self.diverged(format!(
                "the update made {name} non-finite (a non-finite gradient; loss {total})"
            )));
        }
        self.model = model;
        self.step += 1;
        Ok(StepLog {
            kind: StepKind::Train,
            step: self.step,
            loss: Some(total),
            lr: Some(lr),
            seconds: Some(t.elapsed().as_secs_f64()),
            val_unguided: None,
            val_guided: None,
        })
    }

    /// Validation EPE / D1 without guidance and with the run's guidance (hints sampled from
    /// the ground truth at the middle of the density range, fixed seed).
    pub fn validate(&self) -> Result<Option<StepLog>> {
        if self.val_idx.is_empty() {
            return Ok(None);
        }
        let model = self.model.valid();
        let mid = 0.5
            * (self.cfg.guidance.sampling.hint_density[0]
                + self.cfg.guidance.sampling.hint_density[1]);
        let (mut un, mut gu) = (Vec::new(), Vec::new());
        for &i in self.val_idx.iter().take(self.cfg.checkpoint.val_max) {
            let s = self.val.get(i)?;
            let Some(gt) = &s.gt else { continue };
            let pad = Padding::to_multiple(s.left.height, s.left.width, 16);
            model
                .net
                .check_input_size(s.left.height + pad.top, s.left.width + pad.right)?;
            let l = image_tensor(&s.left, pad, &self.plain);
            let r = image_tensor(&s.right, pad, &self.plain);
            let run = |fields: &[QuarterFields], prior: Option<HintPrior>| -> Result<Disparity> {
                let band = model.net.full_band();
                let hook = model.guidance.volume_hook(fields, band, &self.plain);
                let prior = prior.map(std::sync::Arc::new);
                let d = model
                    .net
                    .forward_guided(l.clone(), r.clone(), false, hook, prior, band);
                crate::inference::crop_prediction(
                    d.into_iter().last().expect("pred"),
                    pad,
                    s.left.height,
                    s.left.width,
                )
            };
            un.push(evaluate(&run(&[], None)?, gt, None)?);
            if self.guided() {
                let hints = match &s.hints {
                    Some(h) => h.clone(),
                    None => SparseHints::sample_from_gt(gt, mid, self.cfg.seed ^ i as u64)?,
                };
                let checked =
                    CheckedGuidance::check(&s.left, &hints, &self.gcfg, model.net.max_disp)
                        .map_err(|e| Error::invalid(format!("sample {}", s.name), e.to_string()))?;
                let GuidanceInputs { fields, prior } = checked.inputs(&s.left, pad)?;
                gu.push(evaluate(&run(&[fields], prior)?, gt, None)?);
            }
        }
        if un.is_empty() {
            return Ok(None);
        }
        Ok(Some(StepLog {
            kind: StepKind::Val,
            step: self.step,
            loss: None,
            lr: None,
            seconds: None,
            val_unguided: Some(mean_metrics(&un)),
            val_guided: (!gu.is_empty()).then(|| mean_metrics(&gu)),
        }))
    }

    /// Whether the run has guidance (in the volume or as the hint prior).
    fn guided(&self) -> bool {
        self.gcfg.mode != crate::guidance::GuidanceMode::None || self.gcfg.prior_params().active()
    }

    /// Writes a checkpoint of the current state atomically and prunes old ones.
    pub fn save_checkpoint(&self, best: bool) -> Result<PathBuf> {
        let ckpts = self.out.join("checkpoints");
        let name = format!("step_{:08}", self.step);
        let tmp = ckpts.join(format!(".tmp-{name}"));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
        let mut store = BurnpackStore::from_file(tmp.join("model.bpk")).overwrite(true);
        // `valid()` synchronises BatchNorm running statistics (burn keeps per-thread copies
        // until then) and keeps parameter ids, which the optimiser state refers to.
        self.model
            .valid()
            .save_into(&mut store)
            .map_err(|e| err(&tmp.join("model.bpk"), e))?;
        crash_point("checkpoint.model");
        self.optim
            .save(tmp.join("optim.bpk"))
            .map_err(|e| err(&tmp.join("optim.bpk"), format!("{e:?}")))?;
        crash_point("checkpoint.optim");
        let state = CheckpointState {
            step: self.step,
            best_epe: self.best_epe,
            config: self.cfg.clone(),
            precision: Some(Precision::current().name().to_string()),
        };
        let json = serde_json::to_string_pretty(&state)
            .map_err(|e| Error::invalid("state", e.to_string()))?;
        write_atomic(&tmp.join("state.json"), json.as_bytes())?;
        crash_point("checkpoint.state");
        let dir = ckpts.join(&name);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::rename(&tmp, &dir).map_err(|e| Error::io(&dir, e))?;
        crash_point("checkpoint.renamed");
        write_atomic(&ckpts.join("latest"), name.as_bytes())?;
        crash_point("checkpoint.latest");
        if best {
            let b = ckpts.join("best");
            let btmp = ckpts.join(".tmp-best");
            let _ = std::fs::remove_dir_all(&btmp);
            std::fs::create_dir_all(&btmp).map_err(|e| Error::io(&btmp, e))?;
            for f in ["model.bpk", "state.json"] {
                std::fs::copy(dir.join(f), btmp.join(f)).map_err(|e| Error::io(&btmp, e))?;
            }
            self.export(&btmp.join("psmnet.safetensors"))?;
            crash_point("checkpoint.best");
            let _ = std::fs::remove_dir_all(&b);
            std::fs::rename(&btmp, &b).map_err(|e| Error::io(&b, e))?;
        }
        // Keep the last `keep_last` step folders.
        let mut steps: Vec<PathBuf> = std::fs::read_dir(&ckpts)
            .map_err(|e| Error::io(&ckpts, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("step_"))
            })
            .collect();
        steps.sort();
        let keep = self.cfg.checkpoint.keep_last.max(1);
        for old in steps.iter().take(steps.len().saturating_sub(keep)) {
            let _ = std::fs::remove_dir_all(old);
        }
        Ok(dir)
    }

    /// Writes the network as burn-native safetensors for inference; with guidance in the run,
    /// the file records the guidance and its current parameter values.
    pub fn export(&self, path: &Path) -> Result<()> {
        write_inference_weights(&self.model, &self.gcfg, path).map(|_| ())
    }

    /// Runs until `cfg.steps` or until `stop` is set (then saves and returns).
    /// `on_log` sees every log line (for progress bars).
    pub fn run(&mut self, stop: &AtomicBool, mut on_log: impl FnMut(&StepLog)) -> Result<()> {
        let metrics = self.out.join("metrics.jsonl");
        let ck = self.cfg.checkpoint.clone();
        // A fresh run scores its starting point, so the curves show where it came from.
        if self.step == 0 && ck.validate_every > 0 && self.cfg.steps > 0 {
            if let Some(v) = self.validate()? {
                append_line(&metrics, &v)?;
                on_log(&v);
            }
        }
        while self.step < self.cfg.steps {
            let log = self.step_once()?;
            append_line(&metrics, &log)?;
            on_log(&log);
            crash_point("step.logged");
            let last = self.step == self.cfg.steps;
            let stopping = stop.load(Ordering::SeqCst);
            let mut best = false;
            if (ck.validate_every > 0 && self.step.is_multiple_of(ck.validate_every)) || last {
                if let Some(v) = self.validate()? {
                    let epe = v.val_guided.or(v.val_unguided).map(|m| m.epe);
                    if let Some(e) = epe {
                        if self.best_epe.is_none_or(|b| e < b) {
                            self.best_epe = Some(e);
                            best = true;
                        }
                    }
                    append_line(&metrics, &v)?;
                    on_log(&v);
                }
            }
            if self.step.is_multiple_of(ck.every) || last || stopping || best {
                self.save_checkpoint(best)?;
            }
            if stopping {
                break;
            }
        }
        // Without the `plot` feature the curves stay in metrics.jsonl only.
        #[cfg(feature = "plot")]
        plot_curves(&metrics, &self.out.join("curves.png"))?;
        Ok(())
    }
}

/// The path of the first parameter of `model` with a NaN or infinite value, if any.
fn first_non_finite(model: &GuidedPsmNet) -> Option<String> {
    struct Finder {
        path: Vec<String>,
        found: Option<String>,
    }
    impl burn::module::ModuleVisitor for Finder {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            if self.found.is_some() {
                return;
            }
            let t = param.val();
            let bad = t.clone().is_nan().any().into_scalar::<bool>()
                || t.is_inf().any().into_scalar::<bool>();
            if bad {
                self.found = Some(self.path.join("."));
            }
        }
    }
    let mut f = Finder {
        path: Vec::new(),
        found: None,
    };
    model.visit(&mut f);
    f.found
}

fn mean_metrics(ms: &[Metrics]) -> Metrics {
    let n = ms.len() as f64;
    Metrics {
        epe: ms.iter().map(|m| m.epe).sum::<f64>() / n,
        bad1: ms.iter().map(|m| m.bad1).sum::<f64>() / n,
        bad2: ms.iter().map(|m| m.bad2).sum::<f64>() / n,
        bad3: ms.iter().map(|m| m.bad3).sum::<f64>() / n,
        bad4: ms.iter().map(|m| m.bad4).sum::<f64>() / n,
        bad5: ms.iter().map(|m| m.bad5).sum::<f64>() / n,
        d1: ms.iter().map(|m| m.d1).sum::<f64>() / n,
        valid_px: ms.iter().map(|m| m.valid_px).sum(),
    }
}

fn append_line(path: &Path, log: &StepLog) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    let line = serde_json::to_string(log).map_err(|e| Error::invalid("log", e.to_string()))?;
    writeln!(f, "{line}").map_err(|e| Error::io(path, e))
}

/// Drops log lines after `step` (written after the checkpoint a run resumes from), all of
/// them for `None` (a fresh start).
fn truncate_metrics(path: &Path, step: Option<u64>) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            step.is_some_and(|step| {
                serde_json::from_str::<StepLog>(l).is_ok_and(|s| s.step <= step)
            })
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    write_atomic(path, out.as_bytes())
}

/// Plots training loss and validation EPE from `metrics.jsonl`.
#[cfg(feature = "plot")]
pub(crate) fn plot_curves(metrics: &Path, out: &Path) -> Result<()> {
    let text = std::fs::read_to_string(metrics).map_err(|e| Error::io(metrics, e))?;
    let logs: Vec<StepLog> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let pick = |f: &dyn Fn(&StepLog) -> Option<f64>| -> Vec<(f64, f64)> {
        logs.iter()
            .filter_map(|l| f(l).map(|v| (l.step as f64, v)))
            .collect()
    };
    let mut series = vec![crate::io::plot::Series {
        name: "train loss".into(),
        points: pick(&|l| l.loss),
    }];
    for (name, f) in [
        (
            "val EPE (unguided)",
            &(|l: &StepLog| l.val_unguided.map(|m| m.epe)) as &dyn Fn(&StepLog) -> Option<f64>,
        ),
        ("val EPE (guided)", &|l: &StepLog| {
            l.val_guided.map(|m| m.epe)
        }),
    ] {
        let p = pick(f);
        if !p.is_empty() {
            series.push(crate::io::plot::Series {
                name: name.into(),
                points: p,
            });
        }
    }
    if series[0].points.is_empty() {
        return Ok(());
    }
    crate::io::plot::line_plot(
        out,
        "training curves",
        "step",
        "loss / EPE (px)",
        &series,
        (800, 500),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_kinds_are_written_and_read_as_the_log_files_spell_them() {
        // metrics.jsonl files written before the kind was typed say "train" / "val".
        assert_eq!(
            serde_json::to_string(&StepKind::Train).unwrap(),
            "\"train\""
        );
        let old = r#"{"kind":"val","step":3,"val_unguided":null,"val_guided":null}"#;
        let log: StepLog = serde_json::from_str(old).unwrap();
        assert_eq!((log.kind, log.step), (StepKind::Val, 3));
        let bad = r#"{"kind":"test","step":3}"#;
        assert!(serde_json::from_str::<StepLog>(bad).is_err());
    }

    /// A one-step recipe `NAME.toml` on 4 small synthetic scenes with 5 % hints: `guidance`
    /// added to its `[guidance]` table, `data` (`key = value, ` pairs) to its dataset.
    fn sampling_recipe(name: &str, seed: u64, guidance: &str, data: &str) -> Result<TrainConfig> {
        let text = format!(
            r#"
name = "{name}"
seed = {seed}
steps = 1
[model]
max_disp = 32
spp_pools = [8, 4, 2, 1]
init = "random"
[guidance]
mode = "none"
hint_density = [0.05, 0.05]
{guidance}
[data]
train = {{ kind = "synthetic", width = 128, height = 96, min_disp = 1.0, max_disp = 24.0, layers = 3, {data}count = 4 }}
val_fraction = 0.0
crop = [96, 128]
batch_size = 1
"#
        );
        TrainConfig::from_toml(&text, Path::new(&format!("{name}.toml")))
    }

    /// The hints of the first `n` samples a new run of `cfg` in `dir` draws.
    fn sampled_hints(cfg: TrainConfig, dir: &Path, n: u64) -> Vec<SparseHints> {
        let t = Trainer::new(cfg, dir, false).unwrap();
        (0..n).map(|step| t.sample(step, 0, 0).unwrap().1).collect()
    }

    /// `partial_fraction`: that share of the samples has hints only below a random row (20-70 %
    /// of the height down), the rest over the whole crop; below the cut a sample's hints are
    /// those it has without the option (the cut is drawn after the hints).
    #[test]
    fn partial_coverage_keeps_hints_below_a_random_row_in_its_share_of_samples() {
        let config_thin = |partial: f64, thin: f64| {
            sampling_recipe(
                "partial",
                3,
                &format!("partial_fraction = {partial}"),
                &format!("thin = {thin}, "),
            )
        };
        let config = |partial: f64| config_thin(partial, 0.5).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let hints = |partial: f64| {
            sampled_hints(config(partial), &dir.path().join(format!("{partial}")), 40)
        };
        // The first row with a hint, as a fraction of the height.
        let first_row = |h: &SparseHints| {
            let i = h.data.iter().position(|&d| d > 0.0).unwrap();
            (i / h.width) as f64 / h.height as f64
        };
        let (whole, partial, none) = (hints(0.0), hints(0.5), hints(1.0));
        assert!(whole.iter().all(|h| first_row(h) < 0.1));
        let cut: Vec<f64> = none.iter().map(first_row).collect();
        assert!(cut.iter().all(|&r| (0.2..0.75).contains(&r)), "{cut:?}");
        assert!(
            cut.iter().any(|&r| r < 0.35) && cut.iter().any(|&r| r > 0.55),
            "{cut:?}"
        );
        let n = partial.iter().filter(|h| first_row(h) >= 0.2).count();
        assert!(
            (10..=30).contains(&n),
            "{n} of 40 samples partly covered at 0.5"
        );
        // Below the cut the hints are the whole-image ones of the same sample.
        for (w, p) in whole.iter().zip(&none) {
            let start = p.data.iter().position(|&d| d > 0.0).unwrap() / p.width * p.width;
            assert_eq!(w.data[start..], p.data[start..]);
        }
        let e = config_thin(1.5, 0.5).unwrap_err().to_string();
        assert!(
            e.contains("partial.toml") && e.contains("partial_fraction") && e.contains("1.5"),
            "{e}"
        );
        let e = Trainer::new(
            config_thin(0.0, 2.0).unwrap(),
            &dir.path().join("bad"),
            false,
        )
        .err()
        .expect("thin = 2 is refused")
        .to_string();
        assert!(e.contains("data.thin") && e.contains("probability"), "{e}");
    }

    #[test]
    fn dropouts_remove_the_hints_of_random_discs_in_their_share_of_samples() {
        let config = |dropout: f64| {
            sampling_recipe("dropout", 4, &format!("dropout_fraction = {dropout}"), "")
        };
        let dir = tempfile::tempdir().unwrap();
        let hints = |dropout: f64| {
            sampled_hints(
                config(dropout).unwrap(),
                &dir.path().join(format!("{dropout}")),
                30,
            )
        };
        let (whole, half, all) = (hints(0.0), hints(0.5), hints(1.0));
        // Kept hints are the whole-image sample's, bit for bit; what goes is a share of them.
        let lost = |w: &SparseHints, d: &SparseHints| {
            assert!(w
                .data
                .iter()
                .zip(&d.data)
                .all(|(&a, &b)| b == 0.0 || a == b));
            1.0 - d.count() as f64 / w.count() as f64
        };
        let shares: Vec<f64> = whole.iter().zip(&all).map(|(w, d)| lost(w, d)).collect();
        assert!(shares.iter().all(|&s| s > 0.0 && s < 0.9), "{shares:?}");
        assert!(
            shares.iter().any(|&s| s < 0.05) && shares.iter().any(|&s| s > 0.2),
            "the discs' number and size vary: {shares:?}"
        );
        let n = whole
            .iter()
            .zip(&half)
            .filter(|(w, d)| lost(w, d) > 0.0)
            .count();
        assert!(
            (8..=22).contains(&n),
            "{n} of 30 samples with dropouts at 0.5"
        );
        // (The discs' geometry: `patterns::tests::holes_drop_the_hints_in_random_discs`.)
        let e = config(1.5).unwrap_err().to_string();
        assert!(
            e.contains("dropout.toml") && e.contains("dropout_fraction") && e.contains("1.5"),
            "{e}"
        );
    }
}
