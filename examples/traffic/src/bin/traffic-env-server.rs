//! dscp's env-server program with the traffic environment.
fn main() -> std::process::ExitCode {
    env_server::main_with(dscp_example_traffic::factory)
}
