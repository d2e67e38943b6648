//! `handmodel`: the command line (see `handmodel::cli`). Exit codes: 0 success, 1 an internal or
//! I/O failure, 2 bad input (including clap's own usage errors).

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    handmodel::cli::run(handmodel::cli::Cli::parse())
}
