//! Membership with agent hosts: a host is the unit that dies or leaves, so every agent it runs
//! goes at one boundary. A host SIGKILLed and never restarted is evicted with all its agents
//! (`env-server --evict-after S`), and a host asked to leave (`--leave-at T`, as on SIGTERM)
//! leaves with all its agents and exits 0; either way the others complete the run, and
//! `dscp run --membership` of the recorded log ends bit-identical to it; the evicted host,
//! started again, is refused with the reason. No input may be
//! rejected on the way: a host's agents meet the decision at different points of their
//! iteration, and what one of them sent under the old generation must be dropped as stale by
//! its in-memory neighbours, not filed under the new epoch.

use common::model::placement::{format_ids, parse_ids};
use dscp_tests::deploy::{
    assert_metrics_match_replay_but_one, expect_refusal, expect_success, host_at,
    metrics_rows as metrics, paper_hosts_deployment, replay_membership as replay, second_epoch,
    serial, tail, theta_rows,
};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// The ids of the host process `name` (`agent host <ids>`).
fn ids_of(name: &str) -> Vec<usize> {
    parse_ids(name.trim_start_matches("agent host ")).unwrap()
}

/// Inputs rejected by the agents and the env-server (summary.json).
fn rejected(results: &Path) -> u64 {
    let text = std::fs::read_to_string(results.join("summary.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["dropped"].as_u64().unwrap()
}

#[test]
fn a_host_killed_for_good_is_evicted_with_all_its_agents_and_matches_the_replay() {
    let _one = serial();
    let env_extra = ["--monitor-every", "20", "--evict-after", "1.5"];
    let (dir, file, endpoint, common, mut procs) =
        paper_hosts_deployment("hosts-evict", 150, 3, &env_extra, |_| vec![]);
    assert!(
        procs[0].wait_log("env-server: iteration", Duration::from_secs(120)),
        "no progress; env-server log:\n{}",
        tail(&procs[0].log_text(), 3000)
    );
    let victim = procs.pop().unwrap();
    let gone = ids_of(&victim.name);
    drop(victim); // SIGKILL
    assert!(
        procs[0].wait_log("decision 1:", Duration::from_secs(60)),
        "the host was not evicted; env-server log:\n{}",
        tail(&procs[0].log_text(), 3000)
    );
    // Started again after the eviction, the host resumes its checkpoint, learns the decision
    // and is refused, saying why.
    let mut back = host_at(&dir, &common, &endpoint, &format_ids(&gone), &[]);
    expect_refusal(&mut back, "a comeback under this id is refused");
    expect_success(&mut procs, Duration::from_secs(300));
    // What the comeback sent before it learnt the decision (resend requests) is refused as
    // from a non-member; nothing else may be.
    for p in &procs {
        for line in p
            .log_text()
            .lines()
            .filter(|l| l.contains("rejected input"))
        {
            assert!(
                gone.iter()
                    .any(|g| line.contains(&format!("from agent {g},"))),
                "{}: {line}",
                p.name
            );
        }
    }
    let results = dir.join("results");
    let first = second_epoch(&results, &gone, "evicted");
    let replay = replay(&file, &results.join("membership.jsonl"), &dir, 20);
    let (deployed, local) = (theta_rows(&results), theta_rows(&replay));
    for i in (0..10).filter(|i| !gone.contains(i)) {
        assert!(
            deployed[i] == local[i],
            "agent {i}: the deployed final theta differs from the replay's"
        );
    }
    assert_metrics_match_replay_but_one(&results, &replay, 150);
    println!(
        "host of {gone:?} evicted from iteration {first}; survivors bit-identical to the replay"
    );
}

/// Two threads that keep both cores busy until dropped: under load a host's agents meet a
/// decision at more different points of their iteration (without the stale drop of
/// `AgentCore::drop_held_from` some of what they held was rejected).
struct Load(Arc<AtomicBool>, Vec<std::thread::JoinHandle<()>>);

impl Load {
    fn new() -> Load {
        let stop = Arc::new(AtomicBool::new(false));
        let spin = |stop: Arc<AtomicBool>| {
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    std::hint::spin_loop();
                }
            })
        };
        Load(stop.clone(), vec![spin(stop.clone()), spin(stop)])
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
        for t in self.1.drain(..) {
            let _ = t.join();
        }
    }
}

/// Three runs (the host leaves after iteration 30, 60 or 90), each under load: the race
/// between a decision and the iterations in flight is rare (without the stale drop this test
/// failed in 1 of 7 runs, a version with one leave in 1 of 5).
#[test]
fn a_host_that_asks_to_leave_leaves_with_all_its_agents_and_exits_0() {
    let _one = serial();
    for at in [30, 60, 90] {
        let load = Load::new();
        let leave = |h: usize| match h {
            2 => vec!["--leave-at".to_string(), at.to_string()],
            _ => vec![],
        };
        let run = format!("hosts-leave-{at}");
        let (dir, file, _, _, mut procs) =
            paper_hosts_deployment(&run, 120, 3, &["--monitor-every", "20"], leave);
        let gone = ids_of(&procs[3].name);
        expect_success(&mut procs, Duration::from_secs(300));
        drop(load);
        let results = dir.join("results");
        let first = second_epoch(&results, &gone, "left on request");
        assert!(first > at);
        let replay = replay(&file, &results.join("membership.jsonl"), &dir, 20);
        assert!(
            theta_rows(&results) == theta_rows(&replay),
            "leave at {at}: the final theta (the leavers' included) differs from the replay's"
        );
        assert_eq!(
            metrics(&results),
            metrics(&replay),
            "leave at {at}: metrics.csv"
        );
        assert_eq!(rejected(&results), 0, "leave at {at}: inputs rejected");
        println!("host of {gone:?} left from iteration {first}; bit-identical to the replay");
    }
}
