//! Crash points: named places in the training run and in every atomic write where the
//! process can be made to stop dead, so that the durability tests hit exactly the moments
//! that matter (half a checkpoint on disk, a renamed folder that `latest` does not name yet)
//! whatever the machine's speed. A wall-clock kill hits them only by luck, and on a slow
//! machine not at all (the same idea as PostgreSQL's injection points).
//!
//! The point stops the process with [`std::process::abort`]: no destructor, no flush, no
//! atexit handler runs, which for what reaches the disk is the same as SIGKILL. Nothing
//! happens unless [`CRASH_VAR`] is set, which only tests do.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// `GUIDED_STEREO_CRASH_AT=NAME:N`: abort the N-th time (from 1) the process reaches the
/// crash point `NAME` (one of [`CRASH_POINTS`]). For tests only.
pub const CRASH_VAR: &str = "GUIDED_STEREO_CRASH_AT";

/// Every crash point, in the order a training run reaches them, with what is on disk then.
pub const CRASH_POINTS: &[(&str, &str)] = &[
    (
        "start",
        "the run folder opened and stale temporary folders removed, before the checkpoint is read",
    ),
    (
        "atomic.synced",
        "an atomic write's temporary file written and synced, before its rename (config.toml, state.json, latest, truncated metrics)",
    ),
    (
        "step",
        "the gradients of a step computed, before the optimiser updates the weights",
    ),
    (
        "step.logged",
        "a step's metrics line appended, before its validation and checkpoint",
    ),
    (
        "checkpoint.model",
        "model.bpk written into the temporary checkpoint folder",
    ),
    (
        "checkpoint.optim",
        "optim.bpk (Adam's state) written into the temporary checkpoint folder",
    ),
    (
        "checkpoint.state",
        "state.json written: the temporary folder complete, before its rename",
    ),
    (
        "checkpoint.renamed",
        "the checkpoint folder renamed into place, before `latest` names it",
    ),
    (
        "checkpoint.latest",
        "`latest` names the new checkpoint, before the best copy and the pruning",
    ),
    (
        "checkpoint.best",
        "the temporary best/ folder filled, before its rename over best/",
    ),
];

/// The point and hit number [`CRASH_VAR`] asks for, read once per process.
fn target() -> Option<&'static (String, u64)> {
    static TARGET: OnceLock<Option<(String, u64)>> = OnceLock::new();
    TARGET
        .get_or_init(|| {
            let v = std::env::var(CRASH_VAR).ok()?;
            let parsed = v.rsplit_once(':').and_then(|(name, n)| {
                let known = CRASH_POINTS.iter().any(|(p, _)| *p == name);
                let n = n.parse::<u64>().ok().filter(|&n| n >= 1)?;
                known.then(|| (name.to_string(), n))
            });
            if parsed.is_none() {
                // Only tests set it: a typo must not pass for "the point was never reached".
                eprintln!(
                    "{CRASH_VAR}={v}: expected NAME:N with N >= 1 and NAME one of {}; aborting",
                    CRASH_POINTS
                        .iter()
                        .map(|(p, _)| *p)
                        .collect::<Vec<_>>()
                        .join(", ")
                );
                std::process::abort();
            }
            parsed
        })
        .as_ref()
}

/// Marks the crash point `name`: aborts the process here when [`CRASH_VAR`] asks for this
/// hit of it (saying so on stderr first), does nothing otherwise.
pub fn crash_point(name: &str) {
    debug_assert!(
        CRASH_POINTS.iter().any(|(p, _)| *p == name),
        "unlisted crash point {name}"
    );
    let Some((point, n)) = target() else {
        return;
    };
    if point != name {
        return;
    }
    static HITS: AtomicU64 = AtomicU64::new(0);
    if HITS.fetch_add(1, Ordering::SeqCst) + 1 == *n {
        eprintln!("crash point {name}: hit {n}, aborting");
        std::process::abort();
    }
}
