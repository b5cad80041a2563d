//! A live join (`agent --id K --join --neighbours a,b`): a new process started in the middle
//! of a deployed run asks the env-server to admit it; it becomes a member at the env-server's
//! next boundary (a decision recorded in membership.jsonl) with edges to its neighbours and
//! the theta of its `--initial-theta` file (recorded with the decision), and the run completes with it. `dscp run --membership` of the log ends
//! bit-identical to the deployed run: every agent's final theta, the new one's included, and
//! every metrics.csv value but wall time (the universe of ids grows at the join; nothing
//! before it reads the new id, so the replay, built over the larger universe from the start,
//! is the same run). Bad requests (an id already a member, a neighbour that is not a member)
//! are refused with the reason, and the run goes on. The new agent dead once admitted (before
//! its first checkpoint) and started again is told its admission and catches up; SIGKILLed
//! after its first checkpoint and restarted with the same command it resumes as a member.

use common::protocol::membership::Membership;
use dscp_tests::deploy::{
    agent, expect_refusal, metrics_rows, paper_deployment, replay_membership, serial, tail,
    theta_rows,
};
use std::time::Duration;

/// Iterations of the join run: the refusals and the join take a few seconds of it.
const JOIN_RUN: u64 = 160;

#[test]
fn a_new_agent_joins_a_running_deployment_and_the_run_matches_the_replay_of_its_log() {
    let _one = serial();
    let (dir, file, port, common, mut procs) = paper_deployment(
        "join-paper",
        JOIN_RUN,
        &["--monitor-every", "20"],
        |_| vec![],
    );
    assert!(
        procs[0].wait_log("env-server: iteration", Duration::from_secs(120)),
        "no progress; env-server log:\n{}",
        tail(&procs[0].log_text(), 3000)
    );
    // Refused: an id that is a member already, and a neighbour that is not a member.
    let dup = dir.join("dup-3.json");
    let dup = [
        "--join",
        "--neighbours",
        "1",
        "--state",
        dup.to_str().unwrap(),
    ];
    let mut member = agent(&dir, &common, port, 3, &dup);
    member.name = "agent 3 --join".into();
    let mut stranger = agent(&dir, &common, port, 11, &["--join", "--neighbours", "42"]);
    stranger.name = "agent 11 --join".into();
    expect_refusal(&mut member, "is a member already");
    expect_refusal(&mut stranger, "neighbour 42 is not a member");
    // Admitted: agent 10, between 3 and 7, from a theta of its own.
    let d = dscp_tests::spec("paper-path-planning")
        .build()
        .unwrap()
        .dim();
    let theta: Vec<f64> = (0..d).map(|k| 0.01 * (k % 7) as f64 - 0.02).collect();
    let theta_file = dir.join("theta-10.json");
    std::fs::write(&theta_file, serde_json::to_string(&theta).unwrap()).unwrap();
    let from = ["--initial-theta", theta_file.to_str().unwrap()];
    let args = [&["--join", "--neighbours", "3,7"][..], &from].concat();
    // First it dies once admitted, before its first checkpoint (a test fault): started again
    // it is told the decision made for it, and asks for the first input of its iteration
    // (sent before it subscribed).
    let mut doomed = dscp_tests::deploy::agent_with_env(
        &dir,
        &common,
        &format!("tcp/127.0.0.1:{port}"),
        10,
        &args,
        &[("DSCP_FAULT_EXIT_ON_ADMISSION", "1")],
    );
    let status = doomed.wait_for(Duration::from_secs(120));
    assert!(
        status.is_some_and(|s| s.code() == Some(9)),
        "agent 10 did not die on admission: {status:?}\n{}",
        tail(&doomed.log_text(), 3000)
    );
    let mut joiner = agent(&dir, &common, port, 10, &args);
    // SIGKILLed once admitted and checkpointed, restarted with the same command: it resumes
    // from its checkpoint (whose decisions make it a member), it does not join again.
    let checkpoint = dir.join("state").join("agent-10.json");
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while !checkpoint.exists() && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(
        checkpoint.exists(),
        "agent 10 never checkpointed:\n{}",
        tail(&joiner.log_text(), 3000)
    );
    joiner.child.kill().unwrap();
    joiner.child.wait().unwrap();
    procs.push(agent(&dir, &common, port, 10, &args));
    dscp_tests::deploy::expect_success(&mut procs, Duration::from_secs(300));
    let results = dir.join("results");
    let log_path = results.join("membership.jsonl");
    let log = std::fs::read_to_string(&log_path).unwrap();
    let m = Membership::from_jsonl(&log, "membership.jsonl").unwrap();
    assert_eq!(m.epochs().len(), 2, "membership.jsonl:\n{log}");
    let e = &m.epochs()[1];
    assert!(
        e.is_member(10)
            && e.members.len() == 11
            && e.edges.contains(&(3, 10))
            && e.edges.contains(&(7, 10))
            && e.cause.contains("agent 10 joined"),
        "{log}"
    );
    assert!(e.first > 1 && e.first <= JOIN_RUN, "{log}");
    assert_eq!(
        e.start_theta.get(&10),
        Some(&theta),
        "the recorded initial theta"
    );
    let replay = replay_membership(&file, &log_path, &dir, 20);
    let (deployed, local) = (theta_rows(&results), theta_rows(&replay));
    assert_eq!(
        deployed.len(),
        11,
        "final_theta.json holds the new agent's row"
    );
    assert!(
        deployed == local,
        "the final theta (the new agent's included) differs from the replay's"
    );
    assert!(
        deployed[10].iter().any(|&b| b != 0),
        "the new agent learnt nothing"
    );
    assert_eq!(metrics_rows(&results), metrics_rows(&replay), "metrics.csv");
    println!(
        "agent 10 joined from iteration {}; final theta of 11 agents and every metrics row bit-identical to the replay",
        e.first
    );
}
