//! Scripted membership changes over the network (`membership`): the env-server and one
//! process per id of the universe (agents that join later start with the others and wait),
//! each building the scenario's epochs and switching at the same boundaries. A deployed run
//! must end bit-identical to the in-process run of the same schedule, with every metrics.csv
//! value (but wall time) equal, the epoch and members columns included.

use common::protocol::membership::{Change, EdgeChange, Join};
use common::protocol::scenario::{GraphSpec, ScenarioSpec};
use common::run::sim::InProcess;
use dscp_tests::deploy::{
    agent, agent_with_env, common_args, env_server, expect_success, final_theta_bits, free_port,
    serial, temp_dir, theta_rows, Proc, TempDir,
};
use dscp_tests::spec;
use std::sync::Arc;
use std::time::Duration;

fn in_process(sp: &ScenarioSpec) -> (Vec<u64>, InProcess) {
    let setup = Arc::new(sp.build().unwrap());
    let mut sim = InProcess::with_membership(&setup, &sp.membership().unwrap()).unwrap();
    sim.run_to(sp.iterations).unwrap();
    let bits = sim
        .thetas()
        .as_slice()
        .iter()
        .map(|x| x.to_bits())
        .collect();
    (bits, sim)
}

/// Runs the deployment to completion; returns its folder (results in `results/`).
fn deploy(sp: &ScenarioSpec, run: &str) -> TempDir {
    let dir = temp_dir(run);
    let file = dir.join("scenario.json");
    std::fs::write(&file, sp.to_json_pretty()).unwrap();
    let port = free_port();
    let common = common_args(&file, run, &[]);
    let universe = sp.membership().unwrap().universe();
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "20"])];
    for i in 0..universe {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(300));
    dir
}

fn check(sp: &ScenarioSpec, run: &str) {
    let (local, sim) = in_process(sp);
    let dir = deploy(sp, run);
    let results = dir.join("results");
    assert!(
        final_theta_bits(&results) == local,
        "{run}: the deployed final theta differs from the in-process one"
    );
    // Every metrics row too (wall time aside), against `dscp run` of the same schedule.
    let replay = dscp_tests::deploy::replay_membership(
        &dir.join("scenario.json"),
        &results.join("membership.jsonl"),
        &dir,
        20,
    );
    assert_eq!(
        dscp_tests::deploy::metrics_rows(&results),
        dscp_tests::deploy::metrics_rows(&replay),
        "{run}: metrics.csv differs from the in-process run's"
    );
    let csv = std::fs::read_to_string(results.join("metrics.csv")).unwrap();
    let last: Vec<f64> = csv
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    assert_eq!(last[0], sp.iterations as f64);
    assert_eq!(last[8], sim.setup().first as f64, "{run}: the epoch column");
    assert_eq!(
        last[9],
        sim.setup().n_members() as f64,
        "{run}: the members column"
    );
    println!(
        "{run}: {} iterations across {} epochs, bit-identical",
        sp.iterations,
        sim.stats().epochs + 1
    );
}

#[test]
fn a_scripted_schedule_deployed_is_bit_identical_to_in_process() {
    let _one = serial();
    // The paper scenario: agent 4 leaves, a new agent 10 joins, an edge is added, agent 4
    // comes back (as a join, from theta = 0) at a monitor point (its report there was made
    // with the theta it left with: found by the nemesis).
    let mut paper = spec("paper-path-planning");
    paper.iterations = 80;
    paper.membership = dscp_tests::paper_churn([16, 32, 48, 60]);
    check(&paper, "members-paper");

    // A ring of 30 with the localized push-sum: two replacements, a departure for good and
    // an edge change.
    let mut ring = spec("ring-20");
    ring.name = "ring-30-churn".into();
    ring.graph = GraphSpec::Ring { n: 30 };
    ring.estimates = common::protocol::estimates::EstimatesSpec::LocalPushSum { radius: None };
    ring.iterations = 60;
    ring.membership = vec![
        Change {
            at: 12,
            leave: vec![3],
            join: vec![Join {
                id: 30,
                edges: vec![(30, 2), (30, 4)],
                theta: None,
            }],
            ..Change::default()
        },
        Change {
            at: 24,
            leave: vec![17],
            ..Change::default()
        },
        Change {
            at: 36,
            edges: Some(EdgeChange {
                add: vec![(8, 10)],
                remove: vec![(8, 9)],
            }),
            ..Change::default()
        },
        Change {
            at: 48,
            leave: vec![25],
            join: vec![Join {
                id: 31,
                edges: vec![(31, 24), (31, 26)],
                theta: None,
            }],
            ..Change::default()
        },
    ];
    check(&ring, "members-ring30");
}

/// Crashes under a schedule (docs/MEMBERSHIP.md had them as untested): the paper scenario's
/// scripted leave, join, edge change and comeback, deployed, with processes SIGKILLed and
/// restarted with the same arguments at four points: the joiner (agent 10) while it still
/// waits for its first iteration, the leaver (agent 4) while it is out, the env-server after
/// the join, and agent 0 after its edge was added. Each restored process switches epochs from
/// its checkpoint; the run must end bit-identical to the in-process run of the schedule, with
/// no input rejected.
#[test]
fn a_scripted_schedule_survives_kills_of_a_joiner_a_leaver_and_the_env_server() {
    let _one = serial();
    let mut sp = spec("paper-path-planning");
    sp.name = "paper-churn-kills".into();
    sp.iterations = 200;
    sp.membership = dscp_tests::paper_churn([40, 80, 120, 160]);
    let (local, _) = in_process(&sp);
    let run = "members-kills";
    let dir = temp_dir(run);
    let file = dir.join("scenario.json");
    std::fs::write(&file, sp.to_json_pretty()).unwrap();
    let port = free_port();
    let common = common_args(&file, run, &[]);
    let env_args = ["--monitor-every", "20", "--patience", "60"];
    let agent_args = ["--patience", "60"];
    let universe = sp.membership().unwrap().universe();
    let mut env = env_server(&dir, &common, port, &env_args);
    let mut agents: Vec<Proc> = (0..universe)
        .map(|i| agent(&dir, &common, port, i, &agent_args))
        .collect();
    // (progress line of the env-server to wait for, who is killed then: None = the env-server)
    let kills = [
        (20, Some(10)), // the joiner, before its join at 80
        (60, Some(4)),  // the leaver, out since 40, back at 160
        (100, None),    // the env-server, after the join
        (140, Some(0)), // an agent whose edge (0, 7) came at 120
    ];
    for (at, who) in kills {
        let line = format!("iteration {at}/200");
        assert!(
            env.wait_log(&line, Duration::from_secs(120)),
            "no `{line}` in the env-server's log:\n{}",
            dscp_tests::deploy::tail(&env.log_text(), 3000)
        );
        match who {
            Some(i) => {
                let _ = agents[i].child.kill();
                let _ = agents[i].child.wait();
                agents[i] = agent(&dir, &common, port, i, &agent_args);
            }
            None => {
                let _ = env.child.kill();
                let _ = env.child.wait();
                env = env_server(&dir, &common, port, &env_args);
            }
        }
        println!(
            "{run}: {} killed at `{line}` and restarted",
            who.map_or("the env-server".to_string(), |i| format!("agent {i}"))
        );
    }
    let mut procs = vec![env];
    procs.extend(agents);
    expect_success(&mut procs, Duration::from_secs(300));
    assert!(
        final_theta_bits(&dir.join("results")) == local,
        "{run}: the final theta after the kills differs from the in-process run of the schedule (logs in {})",
        dir.display()
    );
    // Nothing rejected: a restarted agent waiting to come back waits for its comeback (it
    // began it at once, iterations ahead of the members, whose receivers rejected its
    // messages as too far ahead: found by the nemesis, seed 61 trial 2).
    let rejected: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "log"))
        .flat_map(|p| {
            std::fs::read_to_string(p)
                .unwrap_or_default()
                .lines()
                .map(str::to_string)
                .collect::<Vec<_>>()
        })
        .filter(|l| l.contains("rejected input"))
        .collect();
    assert!(
        rejected.is_empty(),
        "{run}: {} inputs rejected, e.g. {}",
        rejected.len(),
        rejected[0]
    );
}

/// A leaver that dies after its last iteration, before its final status (the test fault
/// DSCP_FAULT_EXIT_BEFORE_FINAL_STATUS: it exits with 9 instead of sending it), scripted or
/// live (`--leave-at`). With --evict-after the run ends without the status once the process
/// has been gone that long, also with the env-server restarted after the leaver died: every
/// other row of final_theta.json bit-identical to the in-process run of the schedule (of the
/// recorded log, for the live leave), the leaver's 0, named in summary.json and
/// final_theta.json. (Without --evict-after the env-server waits --patience and aborts,
/// naming the status and what to do.)
#[test]
fn a_scripted_leaver_dead_before_its_final_status_is_given_up_with_evict_after() {
    leaver_dies(false);
}

/// The live leaver's case: the env-server restarted after it died is restored where the
/// leaver is no member and never sees its process go; it must count it as gone from its
/// restart (found by the nemesis, seed 60 trial 17: it waited for the status until
/// --patience; this test failed so before the fix).
#[test]
fn a_live_leaver_dead_before_its_final_status_is_given_up_after_an_env_server_restart() {
    leaver_dies(true);
}

fn leaver_dies(live: bool) {
    let _one = serial();
    let mut sp = spec("paper-path-planning");
    sp.name = "paper-leaver-dies".into();
    sp.iterations = 60;
    if !live {
        sp.membership = vec![Change {
            at: 20,
            leave: vec![4],
            ..Change::default()
        }];
    }
    let run = if live {
        "members-live-leaver-dies"
    } else {
        "members-leaver-dies"
    };
    let dir = temp_dir(run);
    let file = dir.join("scenario.json");
    std::fs::write(&file, sp.to_json_pretty()).unwrap();
    let port = free_port();
    let common = common_args(&file, run, &[]);
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let env_flags = [
        "--monitor-every",
        "20",
        "--evict-after",
        "3",
        "--patience",
        "60",
    ];
    let mut env = env_server(&dir, &common, port, &env_flags);
    let fault = [("DSCP_FAULT_EXIT_BEFORE_FINAL_STATUS", "1")];
    let leave: &[&str] = if live { &["--leave-at", "20"] } else { &[] };
    let mut procs = Vec::new();
    let mut leaver = None;
    for i in 0..10 {
        if i == 4 {
            leaver = Some(agent_with_env(&dir, &common, &endpoint, i, leave, &fault));
        } else {
            procs.push(agent(&dir, &common, port, i, &[]));
        }
    }
    let mut leaver = leaver.unwrap();
    let status = leaver.wait_for(Duration::from_secs(120));
    assert!(
        status.and_then(|s| s.code()) == Some(9),
        "the leaver should have exited with 9 before its final status: {status:?}\n{}",
        leaver.log_text()
    );
    // The env-server SIGKILLed after the leaver died, well past its leave, and restarted.
    assert!(
        env.wait_log("iteration 42/60", Duration::from_secs(120)),
        "{}",
        dscp_tests::deploy::tail(&env.log_text(), 3000)
    );
    env.child.kill().unwrap();
    env.child.wait().unwrap();
    let mut env = env_server(&dir, &common, port, &env_flags);
    expect_success(&mut procs, Duration::from_secs(180));
    assert!(
        env.wait_for(Duration::from_secs(60))
            .is_some_and(|s| s.success()),
        "env-server: {}",
        dscp_tests::deploy::tail(&env.log_text(), 3000)
    );
    let log = env.log_text();
    assert!(
        log.contains("the final status of agents [4] is given up"),
        "{}",
        dscp_tests::deploy::tail(&log, 3000)
    );
    let results = dir.join("results");
    let local = match live {
        true => {
            let log = results.join("membership.jsonl");
            theta_rows(&dscp_tests::deploy::replay_membership(
                &file, &log, &dir, 20,
            ))
        }
        false => {
            let (_, sim) = in_process(&sp);
            let d = sim.setup().dim();
            sim.thetas()
                .as_slice()
                .chunks(d)
                .map(|r| r.iter().map(|x| x.to_bits()).collect())
                .collect()
        }
    };
    let rows = theta_rows(&results);
    assert_eq!(rows.len(), local.len());
    for (i, (got, want)) in rows.iter().zip(&local).enumerate() {
        if i == 4 {
            assert!(got.iter().all(|&x| x == 0), "the leaver's row should be 0");
        } else {
            assert!(
                got == want,
                "agent {i}: the final theta differs from the in-process run"
            );
        }
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["final_status_missing"], serde_json::json!([4]));
    let ft: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("final_theta.json")).unwrap())
            .unwrap();
    assert_eq!(ft["final_status_missing"], serde_json::json!([4]));
}
