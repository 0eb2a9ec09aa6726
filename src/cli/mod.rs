//! The command-line tool, a thin layer over the library: one file per subcommand, the
//! options they share in `args`. Behind the `cli` feature (on by default), so that a
//! library user with `default-features = false` compiles none of clap, indicatif, plotters.

mod args;
mod bench;
mod convert;
mod demo;
mod eval;
mod expand;
mod infer;
mod rectify;
mod train;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "guided-stereo",
    version,
    about = "Deep stereo matching (PSMNet) with sparse depth guidance, on CPU or GPU"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Disparity for a stereo pair, or for directories / globs of pairs.
    Infer(infer::InferArgs),
    /// Runs the bundled Motorcycle pair through the bundled weights and scores it.
    Demo(demo::DemoArgs),
    /// Scores the prediction for a pair against ground truth (EPE, bad-1/2/3, D1).
    Eval(eval::EvalArgs),
    /// Converts an official PyTorch checkpoint to burn-native safetensors.
    Convert(convert::ConvertArgs),
    /// Sparsity expansion of hints over the left image (writes the expanded map).
    Expand(expand::ExpandArgs),
    /// Times the evaluation forward pass (time, GFLOP/s, peak memory).
    Bench(bench::BenchArgs),
    /// Rectifies a raw pair with its calibration (OpenCV stereoCalibrate, Kalibr, ROS).
    Rectify(rectify::RectifyArgs),
    /// Trains (supervised or self-supervised, with or without guidance) from a TOML config.
    Train(train::TrainArgs),
}

/// Parses the command line and runs the subcommand: what the `guided-stereo` binary does.
/// Errors are printed with their chain of causes; the exit code is 1 on error.
pub fn run() -> ExitCode {
    crate::device::configure_cpu_threads();
    let cli = Cli::parse();
    // A bad GUIDED_STEREO_ISA is refused before anything runs (the kernels read it once).
    if let Err(e) = crate::kernels::cpu::Isa::from_env() {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Infer(a) => infer::infer(a),
        Command::Demo(a) => demo::demo(a),
        Command::Eval(a) => eval::eval(a),
        Command::Convert(a) => convert::convert(a),
        Command::Expand(a) => expand::expand(a),
        Command::Bench(a) => bench::bench(a),
        Command::Rectify(a) => rectify::rectify(a),
        Command::Train(a) => train::train(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::guidance::{Downsample, GuidanceMode};

    #[test]
    fn guidance_flags_fill_the_one_guidance_config() {
        let cli = Cli::try_parse_from([
            "guided-stereo",
            "infer",
            "--left",
            "l.png",
            "--right",
            "r.png",
            "--out",
            "d.png",
            "--hints",
            "h.png",
            "--guidance",
            "gsm",
            "--tau",
            "20",
            "--k",
            "7",
            "--downsample",
            "closest",
            "--exact-levels",
            "--prior-logit",
            "3",
            "--reject-radius",
            "25",
        ])
        .unwrap();
        let Command::Infer(a) = cli.command else {
            panic!("infer expected");
        };
        assert_eq!(a.guidance_mode, Some(GuidanceMode::Gsm));
        let g = a.hints.config(GuidanceMode::Gsm);
        assert_eq!(g.mode, GuidanceMode::Gsm);
        assert_eq!((g.tau, g.length, g.k), (20.0, 30, Some(7.0)));
        assert_eq!(g.downsample, Some(Downsample::Closest));
        assert!(g.exact_levels && !g.learnable);
        assert_eq!((g.prior_logit, g.reject_radius), (Some(3.0), Some(25)));
        assert_eq!(
            g.c, None,
            "unset stays unset (the weights' value or the paper's)"
        );
        // A bad value is a parse error that names the flag and the value.
        let e = Cli::try_parse_from([
            "guided-stereo",
            "expand",
            "--left",
            "l.png",
            "--out",
            "o.png",
            "--downsample",
            "cubic",
        ])
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("--downsample") && e.contains("cubic"), "{e}");
    }
}
