//! `guided-stereo convert`: an official PyTorch checkpoint, or a training checkpoint, to
//! burn-native safetensors.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;

use crate::net::weights::{import_pytorch, save_safetensors};
use crate::{Backend, PsmNetConfig, Variant};

#[derive(Args)]
pub(crate) struct ConvertArgs {
    /// Official PyTorch checkpoint (legacy pickle or zip format), or a training checkpoint
    /// (a run's `checkpoints/step_N` or `best` folder, or its `model.bpk`): its guidance is
    /// recorded in the output so that inference with hints uses the trained parameters.
    #[arg(long)]
    pub(crate) input: PathBuf,
    /// Output burn-native `.safetensors`.
    #[arg(long)]
    pub(crate) output: PathBuf,
    /// Network variant of the checkpoint.
    #[arg(long, default_value = "stacked")]
    pub(crate) variant: Variant,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn sha256_file(path: &Path) -> Result<String> {
    use sha2::Digest;
    let bytes = std::fs::read(path).with_context(|| format!("{}", path.display()))?;
    Ok(format!("{:x}", sha2::Sha256::digest(&bytes)))
}

pub(crate) fn convert(a: ConvertArgs) -> Result<()> {
    let step_dir = if a.input.is_dir() {
        Some(a.input.clone())
    } else if a.input.extension().is_some_and(|e| e == "bpk") {
        Some(a.input.parent().unwrap_or(Path::new(".")).to_path_buf())
    } else {
        None
    };
    if let Some(dir) = step_dir {
        let guidance = crate::train::export_checkpoint(&dir, &a.output)?;
        let sha = sha256_file(&a.output)?;
        if a.json {
            println!(
                "{}",
                json!({"input": a.input, "output": a.output, "guidance": guidance, "sha256_output": sha})
            );
        } else {
            println!(
                "{} -> {}\nsha256 output {sha}",
                a.input.display(),
                a.output.display()
            );
            if let Some(g) = guidance {
                println!("trained guidance recorded: {}", serde_json::to_string(&g)?);
            }
        }
        return Ok(());
    }
    let device = Backend::Flex.device()?;
    let net = PsmNetConfig::new().with_variant(a.variant).init(&device)?;
    let (net, report) = import_pytorch(net, &a.input)?;
    save_safetensors(&net, &a.output)?;
    let (sha_in, sha_out) = (sha256_file(&a.input)?, sha256_file(&a.output)?);
    if a.json {
        println!(
            "{}",
            json!({"input": a.input, "output": a.output, "tensors": report.applied,
                   "ignored": report.ignored, "parameters": report.parameters,
                   "sha256_input": sha_in, "sha256_output": sha_out})
        );
    } else {
        println!(
            "{} -> {}: {} tensors, {} parameters ({} keys ignored)\nsha256 input  {sha_in}\nsha256 output {sha_out}",
            a.input.display(),
            a.output.display(),
            report.applied,
            report.parameters,
            report.ignored
        );
    }
    Ok(())
}
