//! dscp's agent program with the traffic environment.
fn main() -> std::process::ExitCode {
    agent::main_with(dscp_example_traffic::factory)
}
