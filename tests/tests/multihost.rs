//! A real multi-host run: `launch/netns.sh` places the env-server and the agents on separate
//! network hosts (Linux network namespaces joined by veth pairs on a bridge) and runs the
//! deployment across them, changing nothing but the endpoints. Needs root and iproute2; where
//! namespaces are unavailable the test says so and skips (CI runs as root, so it runs there).

use dscp_tests::deploy::{final_theta_bits, in_process_bits, serial, temp_dir};
use std::path::Path;
use std::process::Command;

fn namespaces_available() -> Result<(), String> {
    let name = format!("dscp-probe-{}", std::process::id());
    let add = Command::new("ip")
        .args(["netns", "add", &name])
        .output()
        .map_err(|e| format!("no `ip` command: {e}"))?;
    if !add.status.success() {
        return Err(format!(
            "`ip netns add` failed: {}",
            String::from_utf8_lossy(&add.stderr).trim()
        ));
    }
    let _ = Command::new("ip").args(["netns", "del", &name]).status();
    Ok(())
}

#[test]
fn deployment_across_network_namespaces_is_bit_identical() {
    if let Err(why) = namespaces_available() {
        println!(
            "SKIPPED: the multi-host test needs network namespaces (root and iproute2): {why}"
        );
        return;
    }
    let _one = serial();
    let out = temp_dir("netns").join("results");
    let iterations = 150u64;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let net = (std::process::id() % 200 + 20).to_string();
    let o = Command::new("bash")
        .current_dir(&root)
        .env(
            "CARGO_TARGET_DIR",
            dscp_tests::deploy::bin_dir().parent().unwrap(),
        )
        .args([
            "launch/netns.sh",
            "--hosts",
            "3",
            "--net",
            &net,
            "--monitor-every",
            "50",
            "--out",
            &out.display().to_string(),
        ])
        .args([
            "--",
            "--run",
            "netns",
            "--iterations",
            &iterations.to_string(),
        ])
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    println!("{text}");
    assert!(o.status.success(), "netns.sh failed:\n{text}");
    let env_log = std::fs::read_to_string(out.join("logs/env-server.log")).unwrap();
    let address = format!("tcp/10.231.{net}.1:7447");
    assert!(
        env_log.contains(&address),
        "the env-server did not listen on host 0's address {address}"
    );
    let agent_log = std::fs::read_to_string(out.join("logs/agent-5.log")).unwrap();
    assert!(!agent_log.contains("127.0.0.1"), "an agent used loopback");
    let expected = in_process_bits("paper-path-planning", iterations);
    assert_eq!(
        final_theta_bits(&out),
        expected,
        "the multi-host run differs from the in-process run"
    );
    println!("4 hosts (env-server on host 0, agents on hosts 1-3): {iterations} iterations bit-identical to the in-process run");
}
