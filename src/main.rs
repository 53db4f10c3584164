use clap::Parser;
use fesarm::cli::Command;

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
