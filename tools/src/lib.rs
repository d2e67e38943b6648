//! What the load generators share: running a tool's future and turning its outcome into an exit
//! code. The authenticated client channel itself is the product's (`handmodel::client`), since
//! the CLI's chart command uses it too.

/// Runs a load tool's `run` future on a multi-threaded runtime (`threads` workers, at least one;
/// by default one per core) and turns its outcome into the exit code: success when every check
/// passed, failure when one did not or the tool could not run (the error printed after `name`).
pub fn run_load_tool<E: std::fmt::Display>(
    name: &str,
    threads: Option<usize>,
    run: impl std::future::Future<Output = Result<bool, E>>,
) -> std::process::ExitCode {
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    builder.enable_all();
    if let Some(n) = threads {
        builder.worker_threads(n.max(1));
    }
    let runtime = match builder.build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("{name}: cannot start the runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run) {
        Ok(true) => std::process::ExitCode::SUCCESS,
        Ok(false) => std::process::ExitCode::FAILURE,
        Err(e) => {
            eprintln!("{name}: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
