//! `guided-stereo`: the command-line tool. Everything is in the library's `cli` module
//! (feature `cli`, one file per subcommand); this file only picks the allocator.

/// mimalloc keeps the pages of freed 5-D volumes for the next layer instead of returning them
/// to the OS (glibc's malloc unmaps every block over its mmap threshold, so each layer paid
/// page faults and TLB shootdowns).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc's `purge_delay` option (`mi_option_purge_delay` in mimalloc 3's `mimalloc.h`).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory mapped for reuse (unless `MIMALLOC_PURGE_DELAY` says otherwise): a
/// training step re-faults gigabytes of fresh zeroed pages otherwise (15.0 s against 21.7 s at
/// 256x512, peak RSS 4.2 against 3.6 GiB; README "Speed").
fn configure_allocator() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: called once at the start of main, before any other thread exists.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

/// A closed pipe ends the process quietly, as it ends other command-line tools
/// (`guided-stereo eval --json | head`): Rust ignores SIGPIPE, so the write to the closed pipe
/// fails and `println!` panics instead.
#[cfg(unix)]
fn default_sigpipe() {
    // SAFETY: called once at the start of main, before any other thread exists; SIG_DFL is a
    // valid disposition for SIGPIPE.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
}

fn main() -> std::process::ExitCode {
    #[cfg(unix)]
    default_sigpipe();
    configure_allocator();
    guided_stereo::cli::run()
}
