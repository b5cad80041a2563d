//! The stock `agent` binary: the library's program with the built-in environments only.
fn main() -> std::process::ExitCode {
    agent::main_with(common::protocol::scenario::no_custom_env)
}
