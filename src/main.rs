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
        // The reader of a pipe went away (`rlcnn score … | head`): end as
        // any Unix filter does then, quietly, by SIGPIPE.
        Err(e) if cli::process::is_broken_pipe(&e) => {
            drop(runtime_dir);
            cli::process::end_by_sigpipe();
            ExitCode::from(cli::EXIT_FAILURE)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(cli::EXIT_FAILURE)
        }
    }
}
