//! Crashes and message faults in the real deployment (separate processes over Zenoh): agents
//! and the env-server are killed with SIGKILL at random moments and restarted with the same
//! arguments; seeded faults lose, duplicate and delay messages on the wire. The final theta
//! must be bit-identical to the uninterrupted in-process run.

use common::model::rng::{self, Who};
use dscp_tests::deploy::{
    agent, common_args, env_server, expect_success, fault_flags, final_theta_bits, free_port,
    in_process_bits, injected_faults, serial, tail, temp_dir, Proc,
};
use dscp_tests::scenario_path;
use rand::Rng;
use std::time::Duration;

// Long enough for the kill points (5 of them, 0.3-1.5 s apart, each with a restart).
const ITERATIONS: u64 = 120;

fn kill9(p: &mut Proc) {
    let pid = p.child.id().to_string();
    let ok = std::process::Command::new("kill")
        .args(["-9", &pid])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill -9 {pid}");
    let _ = p.child.wait();
}

/// The progress of a run from the env-server logs: the last "iteration t/T" line.
fn progress(dir: &std::path::Path) -> String {
    let mut last = String::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with("env-server") {
            let text = std::fs::read_to_string(e.path()).unwrap_or_default();
            if let Some(l) = text.lines().rev().find(|l| l.contains("iteration ")) {
                last = l.to_string();
            }
        }
    }
    last
}

/// Kills `kills` random processes (agents, or the env-server) at random moments of one run,
/// restarts each at once with the same arguments, and checks the final theta bits.
fn crash_run(run: &str, seed: u64, kills: usize, env_too: bool) -> (usize, usize) {
    let dir = temp_dir(run);
    let port = free_port();
    let it = ITERATIONS.to_string();
    let common = common_args(
        &scenario_path("paper-path-planning"),
        run,
        &["--iterations", &it],
    );
    let env_args = ["--monitor-every", "50", "--patience", "60"];
    let agent_args = ["--patience", "60"];
    let mut env = env_server(&dir, &common, port, &env_args);
    let mut agents: Vec<Proc> = (0..10)
        .map(|i| agent(&dir, &common, port, i, &agent_args))
        .collect();
    let mut r = rng::stream(seed, Who::Graph, 3);
    assert!(
        env.wait_log("starting", Duration::from_secs(60)),
        "the run did not start"
    );
    let mut done = 0;
    let mut restarted = vec![false; agents.len()];
    for k in 0..kills {
        std::thread::sleep(Duration::from_secs_f64(r.random_range(0.3..1.5)));
        if env.child.try_wait().unwrap().is_some() {
            break; // the run ended before this kill point
        }
        let who = if env_too && k % 2 == 1 {
            None
        } else {
            Some(r.random_range(0..10usize))
        };
        let at = progress(&dir);
        match who {
            Some(i) => {
                kill9(&mut agents[i]);
                println!("{run}: kill point {}: agent {i} killed near `{at}`", k + 1);
                agents[i] = agent(&dir, &common, port, i, &agent_args);
                restarted[i] = true;
            }
            None => {
                kill9(&mut env);
                println!("{run}: kill point {}: env-server killed near `{at}`", k + 1);
                env = env_server(&dir, &common, port, &env_args);
            }
        }
        done += 1;
    }
    expect_success(std::slice::from_mut(&mut env), Duration::from_secs(300));
    for (i, a) in agents.iter_mut().enumerate() {
        match a.wait_for(Duration::from_secs(90)) {
            Some(s) if s.success() => {}
            // Killed as the run ended and started again after the env-server had finished
            // and gone: there is no run to rejoin, and it says so (the run's result, checked
            // below, is the env-server's, which ended well).
            Some(_) if restarted[i] && a.log_text().contains("cannot open a Zenoh session") => {
                println!("{run}: agent {i}, started again after the run ended, found no env-server")
            }
            other => panic!(
                "{} ended with {other:?}; log:\n{}",
                a.name,
                tail(&a.log_text(), 3000)
            ),
        }
    }
    let same = final_theta_bits(&dir.join("results"))
        == in_process_bits("paper-path-planning", ITERATIONS);
    assert!(
        same,
        "{run}: the final theta after {done} kills differs from the uninterrupted run (logs in {})",
        dir.display()
    );
    (done, done)
}

#[test]
fn killed_agents_and_env_server_resume_bit_identically() {
    let _one = serial();
    let (a_tried, a_passed) = crash_run("crash-agents", 1, 5, false);
    let (e_tried, e_passed) = crash_run("crash-env", 2, 5, true);
    println!(
        "kill points: {a_tried} agent kills (all passed: {}), {e_tried} mixed agent/env-server kills (all passed: {})",
        a_passed == a_tried,
        e_passed == e_tried
    );
    assert!(
        a_tried >= 2 && e_tried >= 2,
        "too few kill points happened before the end of the run"
    );
}

#[test]
fn message_faults_on_the_wire_are_recovered_bit_identically() {
    let _one = serial();
    let run = "faults";
    let dir = temp_dir(run);
    let port = free_port();
    let iterations = 60u64;
    let it = iterations.to_string();
    let common = common_args(
        &scenario_path("paper-path-planning"),
        run,
        &["--iterations", &it],
    );
    let faults = fault_flags;
    let as_str = |v: &Vec<String>| {
        v.iter()
            .map(|s| s.as_str())
            .collect::<Vec<_>>()
            .join("\u{1}")
    };
    let env_f = faults(1);
    let env_f: Vec<&str> = env_f
        .iter()
        .map(|s| s.as_str())
        .chain(["--monitor-every", "20"])
        .collect();
    let mut procs = vec![env_server(&dir, &common, port, &env_f)];
    let agent_f: Vec<Vec<String>> = (0..10).map(|i| faults(100 + i)).collect();
    for (i, f) in agent_f.iter().enumerate() {
        let s = as_str(f);
        let f: Vec<&str> = s.split('\u{1}').collect();
        procs.push(agent(&dir, &common, port, i, &f));
    }
    expect_success(&mut procs, Duration::from_secs(300));
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        in_process_bits("paper-path-planning", iterations),
        "faults changed the result"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results/summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["dropped"], 0, "nothing invalid was sent");
    let (lost, dup, delayed) = injected_faults(&dir);
    println!("{iterations} iterations over Zenoh: {lost} messages lost, {dup} duplicated, {delayed} delayed; final theta bit-identical; {} copies ignored", summary["duplicates"]);
    assert!(
        lost > 0 && dup > 0 && delayed > 0,
        "no faults were injected"
    );
}

#[test]
fn a_broken_checkpoint_is_refused_naming_the_file() {
    let dir = temp_dir("bad-state");
    std::fs::create_dir_all(dir.join("state")).unwrap();
    let path = dir.join("state").join("agent-2.json");
    std::fs::write(&path, r#"{"run": "bad-state", "core": {"id": 2}}"#).unwrap();
    let common = common_args(&scenario_path("paper-path-planning"), "bad-state", &[]);
    let mut a = agent(&dir, &common, free_port(), 2, &[]);
    let status = a
        .wait_for(Duration::from_secs(20))
        .expect("the agent should exit");
    assert!(!status.success());
    let log = a.log_text();
    assert!(
        log.contains(&path.display().to_string()) && log.contains("field `core"),
        "{log}"
    );
}
