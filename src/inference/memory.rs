//! Memory before the forward: an estimate of a forward's peak from the input size and the
//! disparity range, what this process may use, and a plan (whole image, strips, or a clear
//! error) so that a large input never ends in an out-of-memory kill.
//!
//! **The estimate** is a fit of the measured peak RSS of evaluation forwards on this project's
//! CPU backend (README "Speed" and "Tiled inference": 256x512 576 MiB, 384x1248 1592 MiB,
//! Motorcycle 752x512 padded 1394 MiB, Motorcycle x2 1488x1008 4786 MiB; fit within 4 % of each):
//! 170 MiB plus 3.15 KiB per padded pixel at 192 disparity levels, the pixel part in proportion
//! to the levels (the 5-D cost volumes dominate it). A margin of 15 % is added.

use crate::error::{Error, Result};
use crate::inference::Tiling;

/// Fixed part of the estimate (weights, buffers) in MiB.
const BASE_MIB: f64 = 170.0;
/// MiB per padded pixel at 192 levels.
const PER_PX_MIB: f64 = 3.15 / 1024.0;
/// Safety margin on the estimate.
const MARGIN: f64 = 1.15;
/// Share of the available memory a forward may plan for.
const BUDGET: f64 = 0.8;

/// Estimated peak memory (MiB, margin included) of one evaluation forward on a padded
/// `h x w` input with `max_disp` levels.
pub fn forward_mib(h: usize, w: usize, max_disp: usize) -> f64 {
    MARGIN * (BASE_MIB + PER_PX_MIB * (h * w) as f64 * max_disp as f64 / 192.0)
}

/// The memory this process may plan for, in MiB: `GUIDED_STEREO_MEMORY_MIB` when set (a
/// container's limit, or a test), else Linux's `MemAvailable`; `None` when neither is known
/// (then no plan is made).
pub fn available_mib() -> Option<f64> {
    if let Ok(v) = std::env::var("GUIDED_STEREO_MEMORY_MIB") {
        return v.trim().parse::<f64>().ok().filter(|v| *v > 0.0);
    }
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// How an `h x w` image (unpadded) with `max_disp` levels runs within `available` MiB:
/// `Ok(None)` whole, `Ok(Some(tiling))` in strips of rows (with `overlap` rows of context, the
/// most rows a strip can have within the budget), or an error saying what it needs and what
/// would fit. `min_rows` is the network's smallest input.
pub fn plan(
    (h, w): (usize, usize),
    max_disp: usize,
    overlap: usize,
    min_rows: usize,
    available: f64,
) -> Result<Option<Tiling>> {
    let up = |v: usize| v.div_ceil(16) * 16;
    let (hp, wp) = (up(h), up(w));
    let budget = BUDGET * available;
    let whole = forward_mib(hp, wp, max_disp);
    if whole <= budget {
        return Ok(None);
    }
    // The tallest strip input (a multiple of 16, at least the network's minimum) in budget.
    let px = (budget / MARGIN - BASE_MIB) / (PER_PX_MIB * max_disp as f64 / 192.0);
    let max_input = ((px / wp as f64) as usize / 16) * 16;
    let min_input = up(min_rows.max(2 * up(overlap) + 16));
    if max_input < min_input {
        let strip = forward_mib(min_input, wp, max_disp);
        // The largest multiple of 4 levels whose smallest strip fits.
        let levels_fit = ((budget / MARGIN - BASE_MIB) / (PER_PX_MIB * (min_input * wp) as f64)
            * 192.0) as usize
            / 4
            * 4;
        return Err(Error::invalid(
            "memory",
            format!(
                "{w}x{h} with --max-disp {max_disp} needs about {whole:.0} MiB, and even strips of \
                 {min_input} rows need about {strip:.0} MiB, but {available:.0} MiB are available \
                 (of which {BUDGET} may be planned for; GUIDED_STEREO_MEMORY_MIB overrides \
                 MemAvailable): {}use a smaller image",
                if levels_fit >= 4 {
                    format!("--max-disp {levels_fit} would fit in strips, or ")
                } else {
                    String::new()
                }
            ),
        ));
    }
    Ok(Some(Tiling {
        rows: max_input - 2 * up(overlap),
        overlap,
    }))
}

/// MiB per crop pixel of one training sample at 192 levels: the measured peak of a training
/// step at 256x512, batch 1 (README "Speed": 3309 MiB), less [`BASE_MIB`], per pixel.
const TRAIN_PER_PX_MIB: f64 = (3309.0 - BASE_MIB) / (256.0 * 512.0);

/// Estimated peak memory (MiB, margin included) of one training step: `batch` crops of
/// `h x w` with `max_disp` levels (gradient accumulation does not add to it).
pub(crate) fn train_step_mib(h: usize, w: usize, max_disp: usize, batch: usize) -> f64 {
    MARGIN * (BASE_MIB + TRAIN_PER_PX_MIB * (h * w * batch) as f64 * max_disp as f64 / 192.0)
}

/// Checks before training that a step fits `available` MiB, or says what it needs and what
/// would fit (the batch size, else the crop).
pub(crate) fn check_training(
    crop: [usize; 2],
    max_disp: usize,
    batch: usize,
    available: f64,
) -> Result<()> {
    let need = train_step_mib(crop[0], crop[1], max_disp, batch);
    let budget = BUDGET * available;
    if need <= budget {
        return Ok(());
    }
    let fits_batch = (1..batch)
        .rev()
        .find(|&b| train_step_mib(crop[0], crop[1], max_disp, b) <= budget);
    let hint = match fits_batch {
        Some(b) => format!(
            "batch_size {b} (with accumulation {} for the same batch)",
            batch.div_ceil(b)
        ),
        None => "a smaller data.crop or model.max_disp".into(),
    };
    Err(Error::invalid(
        "memory",
        format!(
            "a training step on {batch} crop(s) of {}x{} with max_disp {max_disp} needs about \
             {need:.0} MiB, but {available:.0} MiB are available (of which {BUDGET} may be \
             planned for; GUIDED_STEREO_MEMORY_MIB overrides MemAvailable): use {hint}",
            crop[1], crop[0]
        ),
    ))
}

/// Peak resident memory of this process so far (`VmHWM`), in bytes, where Linux tells it.
pub(crate) fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// `peak_rss_bytes` in MiB.
pub fn peak_rss_mib() -> Option<f64> {
    peak_rss_bytes().map(|b| b as f64 / 1048576.0)
}

/// Resets the kernel's peak-RSS counter of this process (Linux `clear_refs` 5), so that
/// each benchmark size reports its own peak. Returns false where unsupported.
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_estimate_matches_the_measured_peaks_within_the_margin() {
        // (padded h, w, measured MiB): every estimate covers the measurement, by < 25 %.
        for (h, w, mib) in [
            (256, 512, 576.0),
            (384, 1248, 1592.0),
            (512, 752, 1394.0),
            (1008, 1488, 4786.0),
        ] {
            let e = forward_mib(h, w, 192);
            assert!(
                e >= mib && e < 1.25 * mib,
                "{w}x{h}: estimate {e:.0} vs measured {mib}"
            );
        }
        // Half the levels, a bit over half the pixel part.
        assert!(forward_mib(512, 752, 96) < 0.6 * forward_mib(512, 752, 192));
    }

    #[test]
    fn training_that_does_not_fit_says_what_would() {
        // The measured step (256x512, batch 1) is covered by the estimate.
        let one = train_step_mib(256, 512, 192, 1);
        assert!((3309.0..1.2 * 3309.0).contains(&one), "{one}");
        check_training([256, 512], 192, 1, 24_000.0).unwrap();
        // Batch 4 in 10 GiB: batch 2 fits, with accumulation 2.
        let e = check_training([256, 512], 192, 4, 10_240.0)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("batch_size 2") && e.contains("accumulation 2"),
            "{e}"
        );
        // Nothing fits at batch 1 in 2 GiB: a smaller crop or max_disp.
        let e = check_training([256, 512], 192, 1, 2048.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("512x256") && e.contains("data.crop"), "{e}");
    }

    #[test]
    fn plans_go_whole_then_strips_then_a_clear_error() {
        // Motorcycle, 741x500: whole with plenty of memory.
        assert_eq!(plan((500, 741), 192, 64, 256, 8000.0).unwrap(), None);
        // 1200 MiB available: strips whose estimate fits 80 % of it.
        let t = plan((500, 741), 192, 64, 256, 1200.0)
            .unwrap()
            .expect("strips");
        assert_eq!(t.overlap, 64);
        assert!(t.rows >= 16 && t.rows.is_multiple_of(16), "{t:?}");
        assert!(forward_mib(t.rows + 128, 752, 192) <= 0.8 * 1200.0);
        assert!(
            forward_mib(t.rows + 128 + 16, 752, 192) > 0.8 * 1200.0,
            "the tallest that fits"
        );
        // 600 MiB: not even the smallest strip; the message says what it needs and what fits.
        let e = plan((500, 741), 192, 64, 256, 600.0)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("741x500") && e.contains("MiB") && e.contains("--max-disp"),
            "{e}"
        );
        let e = plan((500, 741), 192, 64, 256, 100.0)
            .unwrap_err()
            .to_string();
        assert!(!e.contains("would fit"), "nothing fits at 100 MiB: {e}");
    }
}
