//! Loss of an agent for good (`env-server --evict-after S`): an agent SIGKILLed and never
//! restarted is removed once its process has been gone for S seconds; the iteration in flight
//! is redone without it by the others, the run completes, and the decision is recorded in
//! membership.jsonl. `dscp run --membership` of that log must end bit-identical to the
//! deployed run: every survivor's final theta, and every metrics.csv value but wall time.
//! The evicted agent, started again, is refused with a message naming the decision.

use dscp_tests::deploy::{
    agent, assert_metrics_match_replay_but_one, env_server, expect_refusal, fault_flags,
    injected_faults, metrics_rows as metrics, paper_deployment, replay_membership as replay,
    second_epoch, serial, tail, theta_rows, Proc,
};
use std::time::Duration;

#[test]
fn an_agent_killed_for_good_is_evicted_and_the_run_matches_the_replay_of_its_log() {
    evicted_run("evict-paper", Also::Nothing);
}

/// The same under the fault injection of every process (docs/MEMBERSHIP.md had it as "not
/// yet"): messages lost, copied and delayed while agent 4 dies, is evicted, and the
/// iteration in flight is redone without it; the result must still be the replay's.
#[test]
fn eviction_under_lost_copied_and_delayed_messages_matches_the_replay() {
    evicted_run("evict-faults", Also::Faults);
}

/// An env-server SIGKILLed and restarted after it decided an eviction (docs/MEMBERSHIP.md had
/// the combination as untested): it resumes from its checkpoint, which holds the decision,
/// and the run still ends as the replay of its log. (It failed before the fix: the restarted
/// join barrier waited for every id, the evicted one too, until the survivors gave up.)
#[test]
fn an_env_server_restarted_after_an_eviction_resumes_it() {
    evicted_run("evict-restart", Also::EnvRestart);
}

/// Waits for the env-server and every agent but `gone` to exit 0 (300 s each at most).
fn expect_success_but(env: &mut Proc, agents: &mut [Proc], gone: usize) {
    for p in std::iter::once(env).chain(
        agents
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| *i != gone)
            .map(|(_, p)| p),
    ) {
        match p.wait_for(Duration::from_secs(300)) {
            Some(s) if s.success() => {}
            other => panic!(
                "{} ended with {other:?}; log:\n{}",
                p.name,
                tail(&p.log_text(), 3000)
            ),
        }
    }
}

/// What happens besides the eviction.
#[derive(Clone, Copy, PartialEq)]
enum Also {
    Nothing,
    /// Seeded faults in every process.
    Faults,
    /// The env-server killed and restarted once the decision is made.
    EnvRestart,
}

/// Iterations of the eviction runs: agent 4 dies after the first progress line (iteration
/// 10), is evicted 1.5 s later and the others go on without it.
const EVICTED_RUN: u64 = 100;

fn evicted_run(run: &str, also: Also) {
    let with_faults = also == Also::Faults;
    let _one = serial();
    // Without faults every iteration is a monitor point, so the iteration a decision redoes
    // is one: an agent that had completed it before it learnt the decision must save and
    // report it again (it did not, and the run waited for its report until it gave up).
    // Under faults every 20: an agent holds its last two reports to send again, and a lost
    // one is asked for only when the env-server falls silent.
    let every: u64 = if with_faults { 20 } else { 1 };
    let mut env_extra: Vec<String> = [
        "--monitor-every",
        &every.to_string(),
        "--evict-after",
        "1.5",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    if with_faults {
        env_extra.extend(fault_flags(1));
    }
    let env_extra: Vec<&str> = env_extra.iter().map(|s| s.as_str()).collect();
    let agent_extra = |i: usize| match with_faults {
        true => fault_flags(100 + i as u64),
        false => vec![],
    };
    let (dir, file, port, common, mut agents) =
        paper_deployment(run, EVICTED_RUN, &env_extra, agent_extra);
    let mut env = agents.remove(0);
    assert!(
        env.wait_log("env-server: iteration", Duration::from_secs(120)),
        "no progress; env-server log:\n{}",
        tail(&env.log_text(), 3000)
    );
    // SIGKILL: no goodbye, its checkpoint stays behind.
    agents[4].child.kill().unwrap();
    let _ = agents[4].child.wait();
    assert!(
        env.wait_log("decision 1:", Duration::from_secs(60)),
        "agent 4 was not evicted; env-server log:\n{}",
        tail(&env.log_text(), 3000)
    );
    // Started again after its eviction, it is refused and says why.
    let mut back = agent(&dir, &common, port, 4, &[]);
    expect_refusal(&mut back, "a comeback under this id is refused");
    if also == Also::EnvRestart {
        env.child.kill().unwrap();
        let _ = env.child.wait();
        env = env_server(&dir, &common, port, &env_extra);
        println!("env-server killed after decision 1 and restarted");
    }
    expect_success_but(&mut env, &mut agents, 4);
    let results = dir.join("results");
    let log_path = results.join("membership.jsonl");
    let first = second_epoch(&results, &[4], "evicted [4]");
    println!("agent 4 evicted from iteration {first}");

    // The replay of the recorded log in one process.
    let replay = replay(&file, &log_path, &dir, every);
    let (deployed, local) = (theta_rows(&results), theta_rows(&replay));
    for i in (0..10).filter(|&i| i != 4) {
        assert!(
            deployed[i] == local[i],
            "agent {i}: the deployed final theta differs from the replay's"
        );
    }
    // Every row the deployment wrote equals the replay's; at most one row is left out (a
    // monitor point whose report agent 4 never sent).
    let rows = assert_metrics_match_replay_but_one(&results, &replay, EVICTED_RUN);
    println!("survivors' final theta and {rows} metrics rows bit-identical to the replay");
    if with_faults {
        let (lost, dup, delayed) = injected_faults(&dir);
        println!("faults injected: {lost} lost, {dup} duplicated, {delayed} delayed");
        assert!(
            lost > 0 && dup > 0 && delayed > 0,
            "no faults were injected: the check proves nothing"
        );
    }
}

/// A graceful leave (`agent --leave-at T`, as on SIGTERM): the agent asks the env-server,
/// which removes it from the boundary after the episode in flight (nothing is redone); it
/// sends its final status and exits 0; the run completes with the others, bit-identical to
/// the replay of its log, the leaver's own final theta included. Started again with the same
/// command while the run goes on (a supervisor restarting a process killed as it ended, its
/// checkpoint removed: nemesis seed 93 trial 4, where it waited for the start and exited 1 at
/// the run's end), it learns that it was released and exits 0.
#[test]
fn an_agent_that_asks_to_leave_leaves_at_the_next_boundary_and_exits_0() {
    let _one = serial();
    let leave = |i: usize| match i {
        3 => vec!["--leave-at".to_string(), "50".to_string()],
        _ => vec![],
    };
    let (dir, file, port, common, mut procs) =
        paper_deployment("leave-paper", 200, &["--monitor-every", "20"], leave);
    let first = procs[4].wait_for(Duration::from_secs(120));
    assert!(
        first.is_some_and(|s| s.success()),
        "the leaver ended with {first:?}: {}",
        tail(&procs[4].log_text(), 3000)
    );
    let mut again = agent(&dir, &common, port, 3, &["--leave-at", "50"]);
    let status = again.wait_for(Duration::from_secs(60));
    let text = again.log_text();
    assert!(
        status.is_some_and(|s| s.success()) && text.contains("released by the env-server"),
        "agent 3 started again ended with {status:?}; log:\n{}",
        tail(&text, 3000)
    );
    assert!(
        procs[0].child.try_wait().unwrap().is_none(),
        "the run ended before the test could start the leaver again"
    );
    dscp_tests::deploy::expect_success(&mut procs, Duration::from_secs(300));
    let results = dir.join("results");
    let log_path = results.join("membership.jsonl");
    let first = second_epoch(&results, &[3], "left on request");
    assert!(
        first > 50,
        "agent 3 left from iteration {first}, asked after 50"
    );
    let replay = replay(&file, &log_path, &dir, 20);
    assert!(
        theta_rows(&results) == theta_rows(&replay),
        "the final theta (the leaver's included) differs from the replay's"
    );
    assert_eq!(metrics(&results), metrics(&replay), "metrics.csv");
    println!("agent 3 left from iteration {first}; bit-identical to the replay");
}

/// The env-server SIGKILLed after a graceful leave and again after an agent died, before the
/// eviction was due (found by launch/nemesis.sh, seed 1 trial 1): the restarted env-server
/// must not wait for the dead agent at its join barrier (the others wait for its messages),
/// but go on and evict it; the leaver's final status, sent once before it exited, must
/// survive the restart; and the run must end only with every survivor's status. Before the
/// fixes the run failed (the barrier), or wrote zeros for the leaver's or a survivor's theta.
#[test]
fn an_env_server_restarted_after_a_leave_and_before_an_eviction_loses_nothing() {
    let _one = serial();
    let env_extra = ["--monitor-every", "20", "--evict-after", "3"];
    let leave = |i: usize| match i {
        3 => vec!["--leave-at".to_string(), "20".to_string()],
        _ => vec![],
    };
    let (dir, file, port, common, mut procs) =
        paper_deployment("leave-evict-restart", 120, &env_extra, leave);
    let mut env = procs.remove(0);
    assert!(
        env.wait_log("env-server: agent 3 exited", Duration::from_secs(120)),
        "agent 3 did not leave; env-server log:\n{}",
        tail(&env.log_text(), 3000)
    );
    // Agent 6 dies for good, and the env-server dies before --evict-after has passed.
    procs[6].child.kill().unwrap();
    let _ = procs[6].child.wait();
    std::thread::sleep(Duration::from_millis(300));
    env.child.kill().unwrap();
    let _ = env.child.wait();
    let mut env = env_server(&dir, &common, port, &env_extra);
    expect_success_but(&mut env, &mut procs, 6);
    let results = dir.join("results");
    let log_path = results.join("membership.jsonl");
    let log = std::fs::read_to_string(&log_path).unwrap();
    let m = common::protocol::membership::Membership::from_jsonl(&log, "membership.jsonl").unwrap();
    let last = m.epochs().last().unwrap();
    // (The leave and the eviction may take effect at one boundary: one epoch then.)
    assert!(
        m.epochs().len() >= 2
            && !last.is_member(3)
            && !last.is_member(6)
            && last.cause.contains("evicted [6]"),
        "membership.jsonl:\n{log}"
    );
    let replay = replay(&file, &log_path, &dir, 20);
    let (deployed, local) = (theta_rows(&results), theta_rows(&replay));
    for i in (0..10).filter(|&i| i != 6) {
        assert!(
            deployed[i] == local[i],
            "agent {i}: the deployed final theta differs from the replay's"
        );
    }
    let rows = assert_metrics_match_replay_but_one(&results, &replay, 120);
    println!("the leaver's and every survivor's final theta and {rows} metrics rows bit-identical to the replay");
}
