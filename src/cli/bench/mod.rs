//! `guided-stereo bench`: times the forward pass and its parts ([`harness`] measures).

pub(crate) mod harness;
pub(crate) mod stream;

use anyhow::Result;
use clap::Args;
use serde_json::json;

use super::args::{parse_size, PrecisionArgs};
use super::demo::demo_pair;
use crate::guidance::{GuidanceConfig, GuidanceMode, SparseHints};
use crate::{Backend, PsmNetConfig, StereoModel, Variant};
use harness::bench_forward;

#[derive(Args)]
pub(crate) struct BenchArgs {
    /// Input sizes HxW (repeatable).
    #[arg(long, default_values = ["256x512"])]
    pub(crate) size: Vec<String>,
    /// Timed runs per size (after one warm-up).
    #[arg(long, default_value_t = 3)]
    pub(crate) runs: usize,
    /// Network variant.
    #[arg(long, default_value = "stacked")]
    pub(crate) variant: Variant,
    /// Disparity levels.
    #[arg(long, default_value_t = 192)]
    pub(crate) max_disp: usize,
    /// Compute backend.
    #[arg(long, default_value = "flex")]
    pub(crate) device: Backend,
    /// Also time sparsity expansion + 1/4 downsampling on the bundled Motorcycle pair
    /// (741x500) with 5 % hints sampled from its ground truth.
    #[arg(long)]
    pub(crate) expansion: bool,
    /// Also time the guided forward in this mode against the unguided one on the bundled
    /// Motorcycle pair, alternating (5 % hints).
    #[arg(long)]
    pub(crate) guided: Option<GuidanceMode>,
    /// Also time one supervised training step (forward, backward, Adam) at the first --size.
    #[arg(long)]
    pub(crate) train: bool,
    /// Also time an N x N fp32 matrix product (the CPU's practical peak, e.g. 2048).
    #[arg(long)]
    pub(crate) gemm: Option<usize>,
    /// Also time PSMNet's 3-D convolutions (forward, dX, dW at the 256x512 cost volume):
    /// burn-flex's ops against this crate's kernels.
    #[arg(long)]
    pub(crate) conv_ops: bool,
    /// Also time the fp32 stride-1 3x3 convolutions of the 256x512 network (aggregation and
    /// features) with the direct kernel against Winograd, alternating (AVX2 CPUs).
    #[arg(long)]
    pub(crate) winograd: bool,
    /// Also run N generated frames at the first --size as a video (`infer --sequence`: the
    /// previous frame's prior and band) against the same frames one by one over every
    /// level, alternating: frames per second and EPE of each (bundled guided weights).
    #[arg(long, value_name = "N")]
    pub(crate) stream: Option<usize>,
    /// --stream: the stream's disparity band (`auto`: from the previous frame, every level
    /// for the first).
    #[arg(long, default_value = "auto", requires = "stream")]
    pub(crate) disp_range: crate::BandChoice,
    /// Skip the plain forward benchmark (with --expansion / --guided / --train / --gemm).
    #[arg(long)]
    pub(crate) no_forward: bool,
    #[command(flatten)]
    pub(crate) precision: PrecisionArgs,
    /// Print one JSON object per measurement on stdout.
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn bench(a: BenchArgs) -> Result<()> {
    let ctx = Ctx {
        precision: a.precision.apply()?.name(),
        // The instruction set the kernels run (GUIDED_STEREO_ISA caps it), in every result.
        isa: crate::kernels::cpu::Isa::current().name(),
        json: a.json,
    };
    let device = a.device.device()?;
    if !a.json {
        println!(
            "kernels: {} (this CPU: {}; {} caps it), precision {}, 3x3x3 convolutions {}",
            ctx.isa,
            crate::kernels::cpu::Isa::detect().name(),
            crate::kernels::cpu::ISA_VAR,
            ctx.precision,
            crate::Conv3dAlgorithm::in_effect().name()
        );
    }
    if !a.no_forward {
        forward(&a, &ctx, &device)?;
    }
    if let Some(n) = a.stream {
        let (h, w) = parse_size(&a.size[0])?;
        let r = stream::bench_stream(n, h, w, a.disp_range, &device)?;
        if a.json {
            println!(
                "{}",
                json!({"mode": "stream", "isa": ctx.isa, "precision": ctx.precision,
                       "conv3d": crate::Conv3dAlgorithm::in_effect().name(), "result": r})
            );
        } else {
            r.print();
        }
    }
    if a.winograd {
        winograd(&a, &ctx);
    }
    if a.conv_ops {
        conv_ops(&a, &ctx);
    }
    if let Some(n) = a.gemm {
        let g = harness::bench_gemm(n, a.runs.max(5), &device);
        ctx.emit("gemm", &g, || {
            format!(
                "fp32 GEMM {n}x{n} on {} ({} threads): min {:.3} s, median {:.3} s -> {:.1} GFLOP/s (min), {:.1} (median)",
                a.device, g.threads, g.min_s, g.median_s, g.gflops_at_min, g.gflops_at_median
            )
        })?;
    }
    if a.train {
        let (h, w) = parse_size(&a.size[0])?;
        let t = harness::bench_train_step(h, w, a.max_disp, a.runs)?;
        ctx.emit("train-step", &t, || {
            format!(
                "train step {}x{} D={} ({} threads): min {:.2} s, median {:.2} s, peak RSS {} MiB",
                h,
                w,
                t.max_disp,
                t.threads,
                t.min_s,
                t.median_s,
                t.peak_rss_mib
                    .map(|m| format!("{m:.0}"))
                    .unwrap_or("?".into())
            )
        })?;
    }
    if a.expansion || a.guided.is_some() {
        guidance(&a, &ctx, &device)?;
    }
    Ok(())
}

/// What every result line carries, and whether they are JSON.
struct Ctx {
    precision: &'static str,
    isa: &'static str,
    json: bool,
}

impl Ctx {
    /// Prints `result` as the `--json` object of `mode` (with the set and precision), or the
    /// text line `text` makes.
    fn emit<T: serde::Serialize>(
        &self,
        mode: &str,
        result: &T,
        text: impl FnOnce() -> String,
    ) -> Result<()> {
        if self.json {
            println!(
                "{}",
                json!({"mode": mode, "isa": self.isa, "precision": self.precision,
                       "result": serde_json::to_value(result)?})
            );
        } else {
            println!("{}", text());
        }
        Ok(())
    }
}

/// The forward at each `--size`.
fn forward(a: &BenchArgs, ctx: &Ctx, device: &burn::prelude::Device) -> Result<()> {
    let net = PsmNetConfig::new()
        .with_variant(a.variant)
        .with_max_disp(a.max_disp)
        .init(device)?;
    for s in &a.size {
        let (h, w) = parse_size(s)?;
        net.check_input_size(h, w)?;
        let r = bench_forward(&net, h, w, a.runs, &a.device.to_string());
        if a.json {
            let mut v = serde_json::to_value(&r)?;
            v["isa"] = json!(ctx.isa);
            v["precision"] = json!(ctx.precision);
            v["conv3d"] = json!(crate::Conv3dAlgorithm::in_effect().name());
            println!("{v}");
            continue;
        }
        println!(
            "{:?} {}x{} D={} on {} ({} threads): min {:.2} s, median {:.2} s, {:.1} GFLOP ({:.1} executed) -> {:.1} GFLOP/s (min), peak RSS {} MiB, load {:?} -> {:?}",
            r.variant,
            h,
            w,
            a.max_disp,
            r.backend,
            r.threads,
            r.min_s,
            r.median_s,
            r.gflop,
            r.executed_gflop,
            r.gflops_at_min,
            r.peak_rss_mib.map(|m| format!("{m:.0}")).unwrap_or("?".into()),
            r.load_before,
            r.load_after
        );
        let st = r.stages_s;
        println!(
            "  stages: features {:.2} s, cost volume {:.2} s, aggregation {:.2} s, regression {:.2} s",
            st.features, st.cost_volume, st.aggregation, st.regression
        );
    }
    Ok(())
}

/// `--winograd`: each layer's tiles against the direct kernel.
fn winograd(a: &BenchArgs, ctx: &Ctx) {
    let rows = harness::bench_winograd(a.runs);
    if rows.is_empty() {
        eprintln!("bench --winograd: the direct kernel needs AVX2, which this CPU lacks");
    }
    for r in rows {
        if a.json {
            println!(
                "{}",
                json!({"mode": "winograd", "isa": ctx.isa, "result": r})
            );
            continue;
        }
        let mut line = format!(
            "{:<36} {:>6.1} GFLOP  direct {:.3} / {:.3} s",
            r.layer, r.gflop, r.direct_s[0], r.direct_s[1]
        );
        for t in &r.tiles {
            line += &format!(
                "  {} {:.3} / {:.3} s = {:.2} / {:.2} (max rel diff {:.1e})",
                t.tile, t.seconds[0], t.seconds[1], t.ratio[0], t.ratio[1], t.max_rel_diff
            );
        }
        println!("{line}");
    }
}

/// `--conv-ops`: burn's 3-D convolutions against ours, forward, dX and dW.
fn conv_ops(a: &BenchArgs, ctx: &Ctx) {
    for r in harness::bench_conv_ops(a.runs) {
        if a.json {
            println!(
                "{}",
                json!({"mode": "conv-op", "isa": ctx.isa, "precision": ctx.precision, "result": r})
            );
            continue;
        }
        for (i, name) in ["forward", "dX", "dW"].into_iter().enumerate() {
            println!(
                "{:<30} {:<8} {:>6.2} GFLOP  burn {:.3}/{:.3} s ({:.1} GFLOP/s)  ours {:.3}/{:.3} s ({:.1} GFLOP/s)  speed-up {:.2}x (median)",
                r.layer,
                name,
                r.gflop,
                r.burn_s[i][0],
                r.burn_s[i][1],
                r.gflop / r.burn_s[i][1],
                r.ours_s[i][0],
                r.ours_s[i][1],
                r.gflop / r.ours_s[i][1],
                r.burn_s[i][1] / r.ours_s[i][1]
            );
        }
    }
}

/// `--expansion` and `--guided MODE` on the bundled pair with 5 % hints.
fn guidance(a: &BenchArgs, ctx: &Ctx, device: &burn::prelude::Device) -> Result<()> {
    let (l, r, gt) = demo_pair()?;
    let hints = SparseHints::sample_from_gt(&gt, 0.05, 0)?;
    if a.expansion {
        let cfg = GuidanceConfig::new().with_mode(GuidanceMode::Fs);
        let e = harness::bench_expansion(&l, &hints, &cfg, a.runs.max(10))?;
        ctx.emit("expansion", &e, || {
            format!(
                "expansion + 1/4 downsampling {}x{}, {} hints, {} threads: min {:.2} ms, median {:.2} ms (coverage {:.1} %)",
                e.width, e.height, e.hints, e.threads, e.min_ms, e.median_ms, 100.0 * e.coverage
            )
        })?;
    }
    if let Some(mode) = a.guided {
        let model = StereoModel::kitti2015(device)?;
        let guidance = model.guidance(GuidanceConfig::new().with_mode(mode))?;
        let g = harness::bench_guided(&model, &l, &r, &hints, &guidance, a.runs)?;
        ctx.emit("guided-vs-unguided", &g, || {
            format!(
                "guided ({}) vs unguided forward {}x{}, {} threads: ratio min {:.3}, median {:.3} (unguided {:?} s, guided {:?} s); guidance work alone min {:.1} ms = {:.2} % of the unguided forward",
                g.mode.name(), g.width, g.height, g.threads, g.ratio_min, g.ratio_median, g.unguided_s, g.guided_s,
                1e3 * harness::min(&g.guidance_s), 100.0 * g.work_ratio_min
            )
        })?;
    }
    Ok(())
}
