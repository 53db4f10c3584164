use clap::Parser;
use fesarm::cli::Command;

/// mimalloc instead of glibc's allocator: the server allocates on the runtime's workers
/// (decoded EMG frames) and frees on the session threads, which glibc served through
/// per-thread arenas and consolidation (`_int_malloc`, `malloc_consolidate`: 17 % of the
/// server's CPU at 300 sessions, `perf record`). At 300 sessions (`fesarm loadtest`,
/// 2 cores) the server's CPU fell from 200 to 158 core-s. Transparent huge pages stay
/// off (`no_thp`): with them 125 core-s, but each of the 300 session threads then kept
/// its own huge page, 3.3 MB per added session against 1.8 (the bar is 2).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    let cli = fesarm::cli::Cli::parse();
    if !matches!(cli.command, Command::Serve(_) | Command::Loadtest(_)) {
        default_sigpipe();
    }
    match fesarm::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::from(2)
        }
    }
}

/// The Rust runtime ignores SIGPIPE, so printing to a closed pipe (`fesarm inspect |
/// head`) panics in `println!`. With the default action the command ends quietly, as any
/// Unix filter does. Servers keep it ignored: a peer that hangs up is a write error to
/// handle, not the end of the process.
fn default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called before any thread starts; SIG_DFL is a valid disposition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
