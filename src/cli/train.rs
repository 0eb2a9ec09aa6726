//! `guided-stereo train`: a training run from a TOML config, resumable, Ctrl-C safe.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use super::args::PrecisionArgs;

#[derive(Args)]
pub(crate) struct TrainArgs {
    /// Training config (TOML), e.g. configs/quick_synthetic.toml.
    #[arg(long)]
    pub(crate) config: PathBuf,
    /// Run folder (default: runs/<name>).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// Continue from the latest checkpoint in the run folder.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Override the number of steps of the config.
    #[arg(long)]
    pub(crate) steps: Option<u64>,
    // Mixed precision: with bf16, the convolutions' forward, input and weight gradients run
    // on AMX with bf16 operands and fp32 sums (on AVX512-BF16 without AMX the forward and
    // input gradients; weight gradients fp32); the weight gradients themselves, BatchNorm,
    // loss, master weights and Adam's state stay fp32. Each checkpoint records it
    // (`state.json`); `--resume` without `--precision` continues in it.
    #[command(flatten)]
    pub(crate) precision: PrecisionArgs,
    /// Print one JSON object per log line on stdout instead of a progress bar.
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn train(a: TrainArgs) -> Result<()> {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    a.precision.apply_for(crate::Workload::Training)?;
    let mut cfg = crate::train::TrainConfig::read(&a.config)?;
    if let Some(s) = a.steps {
        cfg.steps = s;
    }
    let out = a.out.clone().unwrap_or_else(|| cfg.default_out());
    let mut trainer = crate::train::Trainer::new(cfg, &out, a.resume)?;
    // Resumed without --precision: the run's own (no convolution has run yet).
    if let (false, Some(p)) = (a.precision.given(), trainer.recorded_precision()) {
        p.set().with_context(|| {
            format!(
                "{}: the run trained in {p}; pass --precision fp32 to continue it in fp32",
                out.display()
            )
        })?;
        eprintln!("precision: {p} (recorded in the run's checkpoint)");
    }
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                eprintln!("second Ctrl-C: exiting without saving");
                std::process::exit(130);
            }
            eprintln!("Ctrl-C: finishing the step, saving a checkpoint, then exiting");
        })
        .context("installing the Ctrl-C handler")?;
    }
    let total = trainer.cfg.steps;
    let bar = if a.json {
        indicatif::ProgressBar::hidden()
    } else {
        let b = indicatif::ProgressBar::new(total).with_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} step {pos}/{len} {msg} [{elapsed} elapsed, ETA {eta}]",
            )
            .expect("template"),
        );
        b.set_position(trainer.step);
        b
    };
    let json = a.json;
    let b2 = bar.clone();
    trainer.run(&stop, move |log| {
        if json {
            println!("{}", serde_json::to_string(log).unwrap_or_default());
            return;
        }
        match log.kind {
            crate::train::StepKind::Train => {
                b2.set_position(log.step);
                b2.set_message(format!(
                    "loss {:.4} lr {:.1e} {:.1} s/step",
                    log.loss.unwrap_or(f64::NAN),
                    log.lr.unwrap_or(f64::NAN),
                    log.seconds.unwrap_or(f64::NAN)
                ));
            }
            crate::train::StepKind::Val => b2.println(format!(
                "step {}: val EPE unguided {} guided {}",
                log.step,
                log.val_unguided
                    .map(|m| format!("{:.3}", m.epe))
                    .unwrap_or("-".into()),
                log.val_guided
                    .map(|m| format!("{:.3}", m.epe))
                    .unwrap_or("-".into())
            )),
        }
    })?;
    bar.finish_and_clear();
    if !a.json {
        println!(
            "{} at step {}/{}; run folder {}",
            if trainer.step < total {
                "stopped"
            } else {
                "done"
            },
            trainer.step,
            total,
            out.display()
        );
    }
    Ok(())
}
