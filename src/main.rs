//! The `rlcnn` command line: a thin layer over the library. Errors are
//! rendered here, once.

mod cli;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    let runtime_dir = cli::process::private_runtime_dir();
    cli::process::remove_temporary_files_on_signals(runtime_dir.as_ref().map(|d| d.path()));
    match cli::run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(cli::EXIT_FAILURE)
        }
    }
}
