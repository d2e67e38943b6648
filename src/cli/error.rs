//! The one error type of the commands: the operator's input (exit 2) or a failure (exit 1).

use std::process::ExitCode;

/// Why a command failed; each kind has its exit code.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Bad input: exit code 2.
    #[error("{0}")]
    Input(String),
    /// An internal, I/O, database or server failure: exit code 1.
    #[error("{0}")]
    Failure(String),
}

impl CliError {
    pub fn input(msg: impl ToString) -> CliError {
        CliError::Input(msg.to_string())
    }

    pub fn exit_code(&self) -> ExitCode {
        match self {
            CliError::Input(_) => ExitCode::from(2),
            CliError::Failure(_) => ExitCode::from(1),
        }
    }
}
