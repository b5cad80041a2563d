//! The stock `env-server` binary: the library's program with the built-in environments only.
fn main() -> std::process::ExitCode {
    env_server::main_with(common::protocol::scenario::no_custom_env)
}
