//! The networked agent process (one per agent) is the deployment issue's work: it will drive
//! `common::agent::AgentCore` over Zenoh. Until then this binary says so and fails.
fn main() {
    eprintln!(
        "agent: the Zenoh agent process is not built yet; use `dscp run` (the in-process runner)"
    );
    std::process::exit(2);
}
