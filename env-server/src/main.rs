//! The networked environment server is the deployment issue's work: it will drive
//! `common::env_core::EnvCore` over Zenoh. Until then this binary says so and fails.
fn main() {
    eprintln!("env-server: the Zenoh environment server is not built yet; use `dscp run` (the in-process runner)");
    std::process::exit(2);
}
