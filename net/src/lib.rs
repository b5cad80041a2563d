//! The thin networked shell around the sans-IO cores of `common`: the shared command-line
//! network flags, the key expressions, the JSON payload codec and Zenoh session set-up.
//! `agent` and `env-server` are built on it.

pub mod acl;
pub mod args;
pub mod codec;
pub mod faults;
pub mod keys;
pub mod model;
pub mod retransmit;
pub mod session;
pub mod state;
pub mod tls;
pub mod watchdog;

pub use args::{NetArgs, RunArgs};
pub use keys::Keys;

/// A random-enough nonce for one process (pid and clock; it only has to tell two processes
/// that claim the same agent id apart).
pub fn process_nonce() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{:x}{:x}", std::process::id(), nanos & 0xffff_ffff)
}

/// Logs to standard error, filtered by RUST_LOG (default `info`).
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_target(false)
        .init();
}

/// The exit status of a process: 0, or 1 after logging the error as `who: error`.
/// Runs a process's async body on the runtime every dscp process uses (one worker thread),
/// and turns its result into the exit status as `exit_code` does.
pub fn run_program(
    who: &str,
    body: impl std::future::Future<Output = Result<(), String>>,
) -> std::process::ExitCode {
    match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
    {
        Ok(runtime) => {
            watchdog::start(who);
            exit_code(who, runtime.block_on(body))
        }
        Err(e) => exit_code(who, Err(format!("cannot start the async runtime: {e}"))),
    }
}

pub fn exit_code(who: &str, result: Result<(), String>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{who}: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
