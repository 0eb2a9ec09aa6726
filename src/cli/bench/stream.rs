//! `bench --stream N`: frames per second of a video through [`crate::inference::Stream`]
//! (the previous frame's prior and, with `--disp-range auto`, its band) against the same
//! frames one by one over every level, alternating frame by frame so that both see the same
//! minutes of a shared machine. The frames are a generated sequence (slanted, partly weakly
//! textured layers at 4-80 px; the camera pans and the two nearest layers move, as in
//! `examples/temporal.rs`), so the accuracy is measured against its ground truth.

use std::time::Instant;

use anyhow::Result;
use burn::prelude::Device;
use serde::Serialize;

use crate::data::synthetic::{generate_sequence, SequenceMotion, SyntheticConfig};
use crate::eval::metrics::evaluate;
use crate::inference::band::{BandChoice, BandSource};
use crate::inference::{Stream, TemporalPrior};
use crate::{GuidanceConfig, PsmNetConfig, StereoModel, WeightsSource};

/// One way of running the frames.
#[derive(Debug, Clone, Serialize)]
pub struct StreamRun {
    /// `stream` (prior and band from the previous frame) or `frame-by-frame` (every level).
    pub mode: &'static str,
    /// Seconds of each frame (the whole prediction: hints from the previous frame, the
    /// band's choice and edge check, forward, confidence).
    pub seconds: Vec<f64>,
    /// Each frame's band `[min, max)` in px and why it was chosen.
    pub bands: Vec<([usize; 2], BandSource)>,
    /// Each frame's EPE against the generated ground truth, px.
    pub epe: Vec<f64>,
    /// Frames per second over all frames.
    pub fps: f64,
    /// Frames per second from the second frame on (the steady rate of a running stream).
    pub fps_after_first: f64,
}

/// Both ways over the same frames.
#[derive(Debug, Clone, Serialize)]
pub struct StreamBench {
    /// Frame height.
    pub height: usize,
    /// Frame width.
    pub width: usize,
    /// Number of frames.
    pub frames: usize,
    /// The stream, then frame by frame.
    pub runs: Vec<StreamRun>,
}

impl StreamBench {
    /// One line per way: frames per second, each frame's seconds, EPE and band.
    pub(crate) fn print(&self) {
        for run in &self.runs {
            let band = |(b, s): &([usize; 2], BandSource)| {
                format!(
                    "{}:{} {}",
                    b[0],
                    b[1],
                    serde_json::to_value(s).unwrap_or_default()
                )
            };
            println!(
                "{} {}x{}, {} frames: {:.2} frames/s ({:.2} from the second frame on), s per frame {:.2?}, EPE {:.3?}, bands [{}]",
                run.mode,
                self.height,
                self.width,
                self.frames,
                run.fps,
                run.fps_after_first,
                run.seconds,
                run.epe,
                run.bands.iter().map(band).collect::<Vec<_>>().join(", ")
            );
        }
    }
}

/// Runs `frames` generated `h x w` frames through the bundled guided weights as a stream
/// (`band`, default prior) and frame by frame over every level, alternating.
pub(crate) fn bench_stream(
    frames: usize,
    h: usize,
    w: usize,
    band: BandChoice,
    device: &Device,
) -> Result<StreamBench> {
    let model = StereoModel::load(&PsmNetConfig::new(), WeightsSource::Guided, device)?;
    let cfg = SyntheticConfig::video(w, h);
    let seq = generate_sequence(&cfg, 9000, frames.max(1), SequenceMotion::PAN_AND_OBJECTS);
    let base = model.default_guidance(GuidanceConfig::new());
    let mut streams = [
        (
            "stream",
            Stream::new(&model, Some((TemporalPrior::default(), &base)))?,
            band,
        ),
        (
            "frame-by-frame",
            Stream::new(&model, None)?,
            BandChoice::Full,
        ),
    ];
    let mut runs: Vec<StreamRun> = streams
        .iter()
        .map(|(mode, _, _)| StreamRun {
            mode,
            seconds: Vec::new(),
            bands: Vec::new(),
            epe: Vec::new(),
            fps: 0.0,
            fps_after_first: 0.0,
        })
        .collect();
    for (i, f) in seq.iter().enumerate() {
        // Alternate which goes first.
        let order: [usize; 2] = if i % 2 == 0 { [0, 1] } else { [1, 0] };
        for k in order {
            let (_, stream, choice) = &mut streams[k];
            let t = Instant::now();
            let frame = stream.next(&model, &f.pair.left, &f.pair.right, None, None, *choice)?;
            runs[k].seconds.push(t.elapsed().as_secs_f64());
            let b = frame.estimate.band;
            runs[k]
                .bands
                .push(([b.band.start(), b.band.end()], b.source));
            let m = evaluate(&frame.estimate.disparity, &f.pair.disparity, None)?;
            runs[k].epe.push(m.epe);
        }
    }
    for r in &mut runs {
        let total: f64 = r.seconds.iter().sum();
        r.fps = r.seconds.len() as f64 / total;
        let rest = &r.seconds[1..];
        r.fps_after_first = if rest.is_empty() {
            r.fps
        } else {
            rest.len() as f64 / rest.iter().sum::<f64>()
        };
    }
    Ok(StreamBench {
        height: h,
        width: w,
        frames: seq.len(),
        runs,
    })
}
