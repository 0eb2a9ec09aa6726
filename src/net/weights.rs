//! Weights: import of the official PyTorch checkpoints and burn-native (safetensors) files.
//!
//! Import reads the pickle with burn-store's PyTorch reader, which only understands the
//! tensor-storage subset of pickle and never executes code from the file. Keys are mapped
//! from the official names to ours by [`torch_to_burn_key`], a short table that mirrors the
//! official `nn.Sequential` indices; every tensor of the file must be used and every
//! parameter of the model must be filled, with the right shape, or the import fails naming
//! the keys.

use std::collections::BTreeSet;
use std::path::Path;

use burn::prelude::*;
use burn::store::{
    ModuleSnapshot, ModuleStore, PyTorchToBurnAdapter, PytorchStore, SafetensorsStore,
};

use crate::error::{Error, Result};
use crate::guidance::GuidanceConfig;
use crate::io::atomic::tmp_path;
use crate::net::psmnet::{PsmNet, Variant};

/// The converted official KITTI 2015 weights, embedded in the binary (see `checkpoints/`).
pub const KITTI2015_SAFETENSORS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/checkpoints/psmnet_kitti2015.safetensors"
));

/// This project's guided checkpoint (the official weights fine-tuned with f^s in the cost
/// volume, `configs/guided_fs_synthetic.toml` then `configs/guided_fs_stage2.toml`), embedded
/// in the binary; it records its
/// guidance (see [`read_trained_guidance`]).
pub const GUIDED_FS_SAFETENSORS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/checkpoints/psmnet_guided_fs.safetensors"
));

/// The recommended guided model (`--weights guided`): the guided checkpoint above fine-tuned
/// with the hint prior before the soft-argmin active in its forward, on noisy, outlier and
/// LiDAR-like hints (`configs/guided_prior_synthetic.toml`), then on sparse hints and slanted
/// surfaces (`configs/guided_prior_sparse.toml`), then on thin structures and partly covered
/// hints (`configs/guided_prior_mix.toml`); it records that guidance (no
/// volume modulation, the prior with its wide layer, the consistency check), whose values were
/// chosen on generated scenes only (`examples/tune_prior.rs`).
pub const GUIDED_SAFETENSORS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/checkpoints/psmnet_guided.safetensors"
));

/// Maps an official PSMNet state-dict key (with or without the `module.` prefix of
/// `nn.DataParallel`) to the burn path of the same tensor.
///
/// `Ok(None)` means the key is deliberately ignored (`num_batches_tracked`: burn's BatchNorm
/// has no such buffer). Unknown keys are an error naming the key.
///
/// The table, where `cb(0) = conv` and `cb(1) = bn` (a `convbn` is `Sequential(conv, bn)`):
/// - `firstconv.{0,2,4}.j` -> `firstconv.{0,1,2}.cb(j)` (ReLUs sit at the odd indices)
/// - `layerN.i.conv1.0.j` -> `layerN.i.conv1.cb(j)` (`conv1 = Sequential(convbn, ReLU)`)
/// - `layerN.i.{conv2,downsample}.j` -> `layerN.i.{conv2,downsample}.cb(j)`
/// - `branchK.1.j` -> `branchK.conv.cb(j)` (the AvgPool is index 0)
/// - `lastconv.0.j` -> `lastconv.convbn.cb(j)`, `lastconv.2` -> `lastconv.conv`
/// - `dresN.{0,2}.j` -> `aggregation.dresN.{0,1}.cb(j)` (dres0, dres1, basic dres2..4)
/// - `dresN.convM.0.j` (M = 1, 3, 4) or `dresN.convM.j` (M = 2, 5, 6) -> `aggregation.dresN.convM.cb(j)`
/// - `classifK.0.j` / `classify.0.j` -> `aggregation.<head>.convbn.cb(j)`, `.2` -> `.conv`
pub fn torch_to_burn_key(key: &str) -> Result<Option<String>> {
    let k = key.strip_prefix("module.").unwrap_or(key);
    let unknown = || Error::invalid("checkpoint key", format!("'{key}' is not a PSMNet key"));
    let (path, leaf) = k.rsplit_once('.').ok_or_else(unknown)?;
    if leaf == "num_batches_tracked" {
        return Ok(None);
    }
    if !matches!(leaf, "weight" | "bias" | "running_mean" | "running_var") {
        return Err(unknown());
    }
    let segs: Vec<&str> = path.split('.').collect();
    let cb = |j: &str| match j {
        "0" => Some("conv"),
        "1" => Some("bn"),
        _ => None,
    };
    let mapped: Option<String> = match segs.as_slice() {
        ["feature_extraction", "firstconv", i @ ("0" | "2" | "4"), j] => cb(j).map(|c| {
            let idx = i.parse::<usize>().unwrap_or(0) / 2;
            format!("feature_extraction.firstconv.{idx}.{c}")
        }),
        ["feature_extraction", layer @ ("layer1" | "layer2" | "layer3" | "layer4"), b, "conv1", "0", j] => {
            cb(j).map(|c| format!("feature_extraction.{layer}.{b}.conv1.{c}"))
        }
        ["feature_extraction", layer @ ("layer1" | "layer2" | "layer3" | "layer4"), b, conv @ ("conv2" | "downsample"), j] => {
            cb(j).map(|c| format!("feature_extraction.{layer}.{b}.{conv}.{c}"))
        }
        ["feature_extraction", br @ ("branch1" | "branch2" | "branch3" | "branch4"), "1", j] => {
            cb(j).map(|c| format!("feature_extraction.{br}.conv.{c}"))
        }
        ["feature_extraction", "lastconv", "0", j] => {
            cb(j).map(|c| format!("feature_extraction.lastconv.convbn.{c}"))
        }
        ["feature_extraction", "lastconv", "2"] => {
            Some("feature_extraction.lastconv.conv".to_string())
        }
        [dres @ ("dres0" | "dres1" | "dres2" | "dres3" | "dres4"), i @ ("0" | "2"), j] => cb(j)
            .map(|c| {
                let idx = if *i == "0" { 0 } else { 1 };
                format!("aggregation.{dres}.{idx}.{c}")
            }),
        [hg @ ("dres2" | "dres3" | "dres4"), conv @ ("conv1" | "conv3" | "conv4"), "0", j] => {
            cb(j).map(|c| format!("aggregation.{hg}.{conv}.{c}"))
        }
        [hg @ ("dres2" | "dres3" | "dres4"), conv @ ("conv2" | "conv5" | "conv6"), j] => {
            cb(j).map(|c| format!("aggregation.{hg}.{conv}.{c}"))
        }
        [head @ ("classif1" | "classif2" | "classif3" | "classify"), "0", j] => {
            cb(j).map(|c| format!("aggregation.{head}.convbn.{c}"))
        }
        [head @ ("classif1" | "classif2" | "classif3" | "classify"), "2"] => {
            Some(format!("aggregation.{head}.conv"))
        }
        _ => None,
    };
    mapped
        .map(|p| Some(format!("{p}.{leaf}")))
        .ok_or_else(unknown)
}

/// Guesses the variant of a checkpoint from its (mapped) keys: the stacked hourglass has
/// `classif1..3` heads, the basic variant one `classify` head.
pub(crate) fn detect_variant<'a>(mut keys: impl Iterator<Item = &'a str>) -> Option<Variant> {
    keys.find_map(|k| {
        if k.starts_with("aggregation.classif1.") {
            Some(Variant::Stacked)
        } else if k.starts_with("aggregation.classify.") {
            Some(Variant::Basic)
        } else {
            None
        }
    })
}

/// What an import applied, for reports.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ImportReport {
    /// Tensors copied into the model.
    pub applied: usize,
    /// Keys of the file that were ignored on purpose (`num_batches_tracked`).
    pub ignored: usize,
    /// Number of parameters of the model.
    pub parameters: usize,
}

fn weights_err(path: &Path, message: impl Into<String>) -> Error {
    Error::Weights {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn check_apply(path: &Path, result: burn::store::ApplyResult, file_keys: usize) -> Result<usize> {
    let mut problems = Vec::new();
    for e in &result.errors {
        problems.push(format!("{e}"));
    }
    if !result.missing.is_empty() {
        let names: Vec<&str> = result.missing.iter().map(|(k, _)| k.as_str()).collect();
        problems.push(format!(
            "{} model tensors are not in the file, e.g. {}",
            names.len(),
            names.iter().take(5).cloned().collect::<Vec<_>>().join(", ")
        ));
    }
    if !result.unused.is_empty() {
        problems.push(format!(
            "{} tensors of the file are not used by the model, e.g. {}",
            result.unused.len(),
            result
                .unused
                .iter()
                .take(5)
                .cloned()
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    if !problems.is_empty() {
        return Err(weights_err(path, problems.join("; ")));
    }
    if result.applied.len() != file_keys {
        return Err(weights_err(
            path,
            format!(
                "applied {} tensors of {} in the file",
                result.applied.len(),
                file_keys
            ),
        ));
    }
    Ok(result.applied.len())
}

/// Loads an official PyTorch PSMNet checkpoint (legacy torch <= 1.5 pickle or the zip format
/// of torch >= 1.6; a `{'state_dict': ...}` dict or a bare state dict) into `model`.
pub fn import_pytorch(model: PsmNet, path: &Path) -> Result<(PsmNet, ImportReport)> {
    if !path.is_file() {
        return Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    let open = |top: Option<&str>| {
        let store = PytorchStore::from_file(path).map_indices_contiguous(false);
        let mut store = match top {
            Some(t) => store.with_top_level_key(t),
            None => store,
        };
        let tensors = store
            .get_all_tensors()
            .map(|t| t.values().cloned().collect::<Vec<_>>());
        tensors
    };
    // Official checkpoints wrap the state dict in {'state_dict': ...}; accept a bare one too.
    let tensors = match open(Some("state_dict")) {
        Ok(t) if !t.is_empty() => t,
        first => match open(None) {
            Ok(t) if !t.is_empty() => t,
            Ok(_) => return Err(weights_err(path, "the file holds no tensors")),
            Err(e) => {
                let mut why = first.err().map(|e| e.to_string()).unwrap_or_default();
                if why != e.to_string() {
                    why = format!("{why}; {e}");
                }
                return Err(weights_err(
                    path,
                    format!("not a readable PyTorch checkpoint ({why})"),
                ));
            }
        },
    };
    let mut renamed = Vec::with_capacity(tensors.len());
    let mut seen = BTreeSet::new();
    let mut ignored = 0;
    for mut t in tensors {
        match torch_to_burn_key(&t.name).map_err(|e| weights_err(path, e.to_string()))? {
            None => ignored += 1,
            Some(name) => {
                if !seen.insert(name.clone()) {
                    return Err(weights_err(path, format!("duplicate key '{}'", t.name)));
                }
                t.name = name;
                renamed.push(t);
            }
        }
    }
    let n = renamed.len();
    let file_variant = detect_variant(renamed.iter().map(|t| t.name.as_str()));
    let model_variant = model.variant();
    let mut model = model;
    let result = model.apply(renamed, None, Some(Box::new(PyTorchToBurnAdapter)), true);
    let applied = check_apply(path, result, n).map_err(|e| match (e, file_variant) {
        (Error::Weights { path, message }, Some(v)) if v != model_variant => Error::Weights {
            path,
            message: format!(
                "{message} (this looks like a '{}' checkpoint; the model is '{}')",
                v.name(),
                model_variant.name()
            ),
        },
        (e, _) => e,
    })?;
    let parameters = model.num_params();
    Ok((
        model,
        ImportReport {
            applied,
            ignored,
            parameters,
        },
    ))
}

/// Loads burn-native safetensors weights (as written by [`save_safetensors`]).
pub fn load_safetensors(model: PsmNet, path: &Path) -> Result<PsmNet> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    load_safetensors_bytes(model, bytes, path)
}

/// Loads burn-native safetensors weights from memory; `origin` names them in errors.
pub fn load_safetensors_bytes(model: PsmNet, bytes: Vec<u8>, origin: &Path) -> Result<PsmNet> {
    if safetensors::SafeTensors::read_metadata(&bytes).is_err() {
        return Err(weights_err(
            origin,
            "not a safetensors file (truncated or another format)",
        ));
    }
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
        .skip_enum_variants(true)
        .allow_partial(true)
        .validate(false);
    let keys = store
        .keys()
        .map_err(|e| weights_err(origin, e.to_string()))?
        .len();
    let mut model = model;
    let result = model
        .load_from(&mut store)
        .map_err(|e| weights_err(origin, e.to_string()))?;
    check_apply(origin, result, keys)?;
    Ok(model)
}

/// Loads the network part of a training checkpoint (`model.bpk` of a run folder) into
/// `model`; the guidance parameters stored beside it are not needed for that.
pub fn load_training_checkpoint(model: PsmNet, path: &Path, device: &Device) -> Result<PsmNet> {
    use burn::store::BurnpackStore;
    if !path.is_file() {
        return Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    let mut both = crate::net::psmnet::GuidedPsmNet {
        net: model,
        guidance: crate::guidance::GuidanceConfig::new().init(device)?,
    };
    let mut store = BurnpackStore::from_file(path);
    let res = both
        .load_from(&mut store)
        .map_err(|e| weights_err(path, e.to_string()))?;
    let keys = res.applied.len() + res.unused.len();
    check_apply(path, res, keys)?;
    Ok(both.net)
}

/// Metadata key under which a guided checkpoint records the guidance it was trained with
/// (mode and parameter values, JSON of [`GuidanceConfig`]).
pub const GUIDANCE_METADATA_KEY: &str = "guided_stereo.guidance";

/// Writes burn-native safetensors weights atomically (temporary file, then rename).
pub fn save_safetensors(model: &PsmNet, path: &Path) -> Result<()> {
    save_safetensors_with(model, None, path)
}

/// Writes weights trained with guidance in the cost volume together with that guidance, so
/// that inference with hints uses the trained parameters unless told otherwise.
pub fn save_guided_safetensors(
    model: &PsmNet,
    guidance: &GuidanceConfig,
    path: &Path,
) -> Result<()> {
    save_safetensors_with(model, Some(guidance), path)
}

fn save_safetensors_with(
    model: &PsmNet,
    guidance: Option<&GuidanceConfig>,
    path: &Path,
) -> Result<()> {
    let tmp = tmp_path(path);
    // At most one metadata entry: burn keeps metadata in a HashMap, whose order would make
    // the bytes (and the sha256 recorded in checkpoints/README.md) differ from run to run.
    let mut store = SafetensorsStore::from_file(&tmp)
        .clear_metadata()
        .skip_enum_variants(true)
        .overwrite(true);
    if let Some(g) = guidance {
        let json = serde_json::to_string(g).map_err(|e| weights_err(path, e.to_string()))?;
        store = store.metadata(GUIDANCE_METADATA_KEY, json);
    }
    model
        .save_into(&mut store)
        .map_err(|e| weights_err(path, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// The guidance the bundled guided checkpoint ([`GUIDED_SAFETENSORS`]) recorded: the hint
/// prior before the soft-argmin with its consistency check and wide layer, nothing in the
/// cost volume. What weights that recorded none use with hints
/// (`StereoModel::default_guidance`). Read once from the embedded file's header.
pub fn bundled_guidance() -> &'static GuidanceConfig {
    static BUNDLED: std::sync::LazyLock<GuidanceConfig> = std::sync::LazyLock::new(|| {
        read_trained_guidance(
            GUIDED_SAFETENSORS,
            Path::new("<embedded psmnet_guided.safetensors>"),
        )
        .ok()
        .flatten()
        .expect("the bundled guided checkpoint records its guidance (a unit test checks it)")
    });
    &BUNDLED
}

/// The guidance a safetensors weight file was trained with, if it records one
/// ([`save_guided_safetensors`]); `origin` names the file in errors.
pub fn read_trained_guidance(bytes: &[u8], origin: &Path) -> Result<Option<GuidanceConfig>> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|_| {
        weights_err(
            origin,
            "not a safetensors file (truncated or another format)",
        )
    })?;
    let Some(text) = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(GUIDANCE_METADATA_KEY))
    else {
        return Ok(None);
    };
    let cfg: GuidanceConfig = serde_json::from_str(text)
        .map_err(|e| weights_err(origin, format!("metadata '{GUIDANCE_METADATA_KEY}': {e}")))?;
    cfg.validate()
        .map_err(|e| weights_err(origin, format!("metadata '{GUIDANCE_METADATA_KEY}': {e}")))?;
    Ok(Some(cfg))
}

#[cfg(test)]
mod tests {
    use super::torch_to_burn_key;

    /// The guidance weights without one fall back to: the bundled guided checkpoint's hint
    /// prior, nothing in the cost volume.
    #[test]
    fn the_bundled_guidance_is_the_guided_checkpoints_prior() {
        let g = super::bundled_guidance();
        assert_eq!(g.mode, crate::guidance::GuidanceMode::None);
        assert_eq!(
            (g.prior_logit, g.prior_temp, g.prior_width, g.reject),
            (Some(40.0), Some(3.0), Some(0.5), Some(3.0))
        );
        assert_eq!(g.prior_wide_logit, Some(15.0));
    }

    fn map(k: &str) -> String {
        torch_to_burn_key(k).unwrap().unwrap()
    }

    #[test]
    fn official_keys_map_to_burn_paths() {
        assert_eq!(
            map("module.feature_extraction.firstconv.4.1.running_var"),
            "feature_extraction.firstconv.2.bn.running_var"
        );
        assert_eq!(
            map("module.feature_extraction.layer2.0.conv1.0.0.weight"),
            "feature_extraction.layer2.0.conv1.conv.weight"
        );
        assert_eq!(
            map("module.feature_extraction.layer2.0.downsample.1.bias"),
            "feature_extraction.layer2.0.downsample.bn.bias"
        );
        assert_eq!(
            map("module.feature_extraction.branch1.1.0.weight"),
            "feature_extraction.branch1.conv.conv.weight"
        );
        assert_eq!(
            map("feature_extraction.lastconv.2.weight"),
            "feature_extraction.lastconv.conv.weight"
        );
        assert_eq!(
            map("module.dres0.2.1.weight"),
            "aggregation.dres0.1.bn.weight"
        );
        assert_eq!(
            map("module.dres4.conv1.0.0.weight"),
            "aggregation.dres4.conv1.conv.weight"
        );
        assert_eq!(
            map("module.dres2.conv5.0.weight"),
            "aggregation.dres2.conv5.conv.weight"
        );
        assert_eq!(
            map("module.classif3.2.weight"),
            "aggregation.classif3.conv.weight"
        );
        assert_eq!(
            map("module.classify.0.1.running_mean"),
            "aggregation.classify.convbn.bn.running_mean"
        );
        assert_eq!(
            torch_to_burn_key("module.dres0.0.1.num_batches_tracked").unwrap(),
            None
        );
    }

    #[test]
    fn unknown_keys_are_named_in_the_error() {
        for k in [
            "module.fc.weight",
            "module.dres0.1.0.weight",
            "nonsense",
            "module.classif1.2.scale",
        ] {
            let e = torch_to_burn_key(k).unwrap_err().to_string();
            assert!(e.contains(k), "{e}");
        }
    }
}
