//! The `edmpose` command line. Exit codes: 0 ok, 2 bad input, 3 internal error.

use std::process::ExitCode;

use clap::Parser;
use edmpose_cli::args::Cli;
use edmpose_cli::commands::{error_class, run};

fn main() -> ExitCode {
    // Die quietly on a closed pipe (`edmpose … | head`) like other Unix tools, instead of
    // panicking in println!.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    // A panic is a bug: say so, and exit 3 like any internal failure (not Rust's 101).
    std::panic::set_hook(Box::new(|info| {
        eprintln!(
            "error: internal error (a bug in edmpose, please report it with the command and \
             its input): {info}"
        );
    }));
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            match error_class(&e) {
                edmpose::ErrorClass::Input => ExitCode::from(2),
                edmpose::ErrorClass::Environment => ExitCode::from(3),
                edmpose::ErrorClass::Internal => {
                    eprintln!(
                        "  (this is edmpose's failure, not the input's: please report it with \
                         the command and its input)"
                    );
                    ExitCode::from(3)
                }
            }
        }
        Err(_) => ExitCode::from(3),
    }
}
