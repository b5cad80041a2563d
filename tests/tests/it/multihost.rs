//! A real multi-host run: `launch/netns.sh` places the env-server and the agents on separate
//! network hosts (Linux network namespaces joined by veth pairs on a bridge) and runs the
//! deployment across them, changing nothing but the endpoints. Needs root and iproute2; where
//! namespaces are unavailable the test says so and skips (CI runs as root, so it runs there).

use dscp_tests::deploy::{final_theta_bits, in_process_bits, serial, temp_dir};
use std::path::Path;
use std::process::Command;

fn namespaces_available() -> Result<(), String> {
    // Unique per call: the two tests of this file probe at the same time.
    static PROBES: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let k = PROBES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = format!("dscp-probe-{}-{k}", std::process::id());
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

/// Runs `cmd` (a `launch/netns.sh` invocation) and returns what it printed; panics with it
/// if it failed.
fn netns_output(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "netns.sh failed:\n{text}");
    text
}

/// Runs `launch/netns.sh` (4 hosts: the env-server on host 0, agents on hosts 1-3) for run
/// `run`, with `--tls` when `tls`, and checks that the env-server listened on host 0's address
/// with the expected scheme, that no agent used loopback, and that the result is bit-identical
/// to the in-process run.
fn across_namespaces(run: &str, iterations: u64, tls: bool) {
    let _one = serial();
    let dir = temp_dir(run);
    let out = dir.join("results");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let net = (std::process::id() % 200 + 20 + u32::from(tls)).to_string();
    let mut cmd = Command::new("bash");
    cmd.current_dir(&root)
        .env(
            "CARGO_TARGET_DIR",
            dscp_tests::deploy::bin_dir().parent().unwrap(),
        )
        .args(["launch/netns.sh", "--hosts", "3", "--net", &net])
        .args(["--monitor-every", "50", "--out", &out.display().to_string()]);
    if tls {
        cmd.arg("--tls").arg(dir.join("acl"));
    }
    cmd.args(["--", "--run", run, "--iterations", &iterations.to_string()]);
    let text = netns_output(&mut cmd);
    println!("{text}");
    let env_log = std::fs::read_to_string(out.join("logs/env-server.log")).unwrap();
    let scheme = if tls { "tls" } else { "tcp" };
    let address = format!("{scheme}/10.231.{net}.1:7447");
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
        "the multi-host {scheme} run differs from the in-process run"
    );
    println!("4 hosts (env-server on host 0, agents on hosts 1-3, {scheme}): {iterations} iterations bit-identical to the in-process run");
}

#[test]
fn deployment_across_network_namespaces_is_bit_identical() {
    if let Err(why) = namespaces_available() {
        println!(
            "SKIPPED: the multi-host test needs network namespaces (root and iproute2): {why}"
        );
        return;
    }
    across_namespaces("netns", 150, false);
}

/// The same across hosts with mutual TLS (certificates naming host 0's address), user/password
/// and ACL: the deployment of docs/DEPLOYMENT.md, "Across untrusted networks".
#[test]
fn mutual_tls_across_network_namespaces_is_bit_identical() {
    if let Err(why) = namespaces_available() {
        println!(
            "SKIPPED: the multi-host TLS test needs network namespaces (root and iproute2): {why}"
        );
        return;
    }
    across_namespaces("netns-tls", 100, true);
}

/// Agent hosts across network hosts (`launch/netns.sh --hosts 4 --agent-hosts`): ring-100 in
/// 4 `agent --ids` processes, one per namespace, the edges between them over the bridge;
/// bit-identical to the in-process run. (N = 1,000 the same way is in docs/SCALING.md's figures.)
#[test]
fn agent_hosts_across_network_namespaces_are_bit_identical() {
    if let Err(why) = namespaces_available() {
        println!("SKIPPED: the multi-host test of agent hosts needs network namespaces: {why}");
        return;
    }
    let _one = serial();
    let run = "netns-hosts";
    let dir = temp_dir(run);
    let out = dir.join("results");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let net = (std::process::id() % 200 + 22).to_string();
    let scenario = dscp_tests::scenario_path("ring-100");
    let overrides = ["--iterations", "30", "--estimates", "local_push_sum"];
    let mut cmd = Command::new("bash");
    cmd.current_dir(&root)
        .env(
            "CARGO_TARGET_DIR",
            dscp_tests::deploy::bin_dir().parent().unwrap(),
        )
        .args([
            "launch/netns.sh",
            "--hosts",
            "4",
            "--agent-hosts",
            "--net",
            &net,
        ])
        .args(["--monitor-every", "0", "--out", &out.display().to_string()])
        .args(["--", "--run", run, "--scenario", scenario.to_str().unwrap()])
        .args(overrides);
    netns_output(&mut cmd);
    let hosts: Vec<_> = std::fs::read_dir(out.join("logs"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("host-"))
        .collect();
    assert_eq!(hosts.len(), 4, "one agent host log per network host");
    let expected = dscp_tests::deploy::dscp_run_bits(&scenario, &overrides, &dir);
    assert_eq!(
        final_theta_bits(&out),
        expected,
        "ring-100 in 4 agent hosts across namespaces differs from the in-process run"
    );
    println!("ring-100 in 4 agent hosts on 4 network hosts: bit-identical to the in-process run");
}
