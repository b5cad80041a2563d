//! The networked deployment: an env-server and one process per agent over Zenoh on
//! localhost. It must be the same algorithm (bit-identical final theta against the
//! in-process runner), keep to the paper's locality (audited from a recorder on
//! `dscp/<run>/**`), and end every failure in a clear error within its timeout.

use common::model::graph::Graph;
use common::run::sim::InProcess;
use dscp_tests::deploy::{
    agent, common_args, env_server, expect_success, final_theta_bits, free_port, serial, tail,
    temp_dir, Proc, TempDir,
};
use dscp_tests::{scenario_path, spec, theta_bits};
use std::sync::Arc;
use std::time::Duration;

/// Runs the deployment to completion; returns its folder (results in `results/`).
fn deploy(name: &str, run: &str, overrides: &[&str]) -> TempDir {
    let dir = temp_dir(run);
    let port = free_port();
    let common = common_args(&scenario_path(name), run, overrides);
    let n = spec(name).build().unwrap().n();
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "50"])];
    for i in 0..n {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(240));
    dir
}

fn in_process_bits(name: &str, kappa_p: u32, kappa_r: u32, iterations: u64) -> Vec<u64> {
    let mut sp = spec(name);
    sp.kappa_p = kappa_p;
    sp.kappa_r = kappa_r;
    sp.iterations = iterations;
    let mut sim = InProcess::new(Arc::new(sp.build().unwrap()));
    for _ in 0..iterations {
        sim.run_iteration().unwrap();
    }
    theta_bits(&sim)
}

#[test]
fn distributed_run_is_bit_identical_to_in_process() {
    let _one = serial();
    for (name, kp, kr, run) in [
        ("paper-path-planning", 2, 1, "ident-kp2"),
        ("paper-path-planning", 0, 1, "ident-kp0"),
        ("power-control", 1, 1, "ident-power"),
    ] {
        let iterations = 50;
        let (kp_s, kr_s, it_s) = (kp.to_string(), kr.to_string(), iterations.to_string());
        let dir = deploy(
            name,
            run,
            &[
                "--kappa-p",
                &kp_s,
                "--kappa-r",
                &kr_s,
                "--iterations",
                &it_s,
            ],
        );
        let results = dir.join("results");
        let net = final_theta_bits(&results);
        let local = in_process_bits(name, kp, kr, iterations);
        assert_eq!(net.len(), local.len());
        assert!(
            net == local,
            "{name}, kappa_p = {kp}: the distributed final theta differs from the in-process one"
        );
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(results.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(
            summary["dropped"], 0,
            "{name}: inputs were dropped in a clean run"
        );
        let rows = std::fs::read_to_string(results.join("metrics.csv"))
            .unwrap()
            .lines()
            .count();
        assert_eq!(
            rows,
            1 + 1 + iterations as usize / 50,
            "{name}: metrics.csv rows"
        );
        println!(
            "{name}, kappa_p = {kp}, kappa_r = {kr}: {iterations} iterations, bit-identical; {}",
            summary["iterations_per_s"]
        );
    }
}

#[test]
fn locality_audit_of_every_message() {
    let _one = serial();
    audit("paper-path-planning", "audit", &["--iterations", "30"]);
}

/// The localized push-sum over 50 agent processes: bit-identical to the in-process run, and
/// every entry j of every mix message on edge l -> i has l and i in B_j = N^R_j.
#[test]
fn local_push_sum_deployment_is_bit_identical_and_local() {
    let _one = serial();
    let overrides = ["--iterations", "30", "--estimates", "local_push_sum"];
    let dir = audit("ring-50", "audit-local", &overrides);
    let results = dir.join("results");
    let mut sp = spec("ring-50");
    sp.iterations = 30;
    sp.estimates = common::protocol::estimates::EstimatesSpec::LocalPushSum { radius: None };
    let mut sim = InProcess::new(Arc::new(sp.build().unwrap()));
    sim.run_to(30).unwrap();
    let local = theta_bits(&sim);
    assert!(
        final_theta_bits(&results) == local,
        "ring-50, local push-sum: the distributed final theta differs from the in-process one"
    );
}

/// The locality audit across membership changes: the paper scenario with a leave, a join of
/// a new id, an edge added and a comeback (11 processes); every message is checked against
/// the graph of the epoch of its iteration.
#[test]
fn locality_audit_holds_within_every_epoch() {
    let _one = serial();
    let mut sp = spec("paper-path-planning");
    sp.name = "paper-audit-churn".into();
    sp.membership = dscp_tests::paper_churn([8, 14, 20, 26]);
    let dir = temp_dir("audit-churn-spec");
    let file = dir.join("scenario.json");
    std::fs::write(&file, sp.to_json_pretty()).unwrap();
    audit_spec(sp, &file, "audit-churn", &["--iterations", "32"]);
}

/// Runs `name` with a recorder on `dscp/<run>/**` and checks every recorded message against
/// the information structure; returns the run's folder (results in `results/`).
fn audit(name: &str, run: &str, overrides: &[&str]) -> TempDir {
    audit_spec(spec(name), &scenario_path(name), run, overrides)
}

/// `audit` of the scenario `sp` (written in `file`): each message is checked against the
/// graph of the membership epoch of its iteration.
fn audit_spec(
    mut sp: common::protocol::scenario::ScenarioSpec,
    file: &std::path::Path,
    run: &str,
    overrides: &[&str],
) -> TempDir {
    common::run::cli::Overrides {
        estimates: overrides
            .windows(2)
            .find(|w| w[0] == "--estimates")
            .map(|w| w[1].to_string()),
        ..Default::default()
    }
    .apply(&mut sp)
    .unwrap();
    let s = sp.build().unwrap();
    let (kp, kr) = (s.spec.kappa_p, s.spec.kappa_r);
    let radius = s.spec.estimates.radius(kp);
    // The graph and members of the epoch of iteration t.
    let membership = sp.membership().unwrap();
    let graphs: Vec<Graph> = membership
        .epochs()
        .iter()
        .map(|e| e.graph(s.n()).unwrap())
        .collect();
    let epoch_of = |t: u64| {
        let k = membership.epochs().partition_point(|e| e.first <= t).max(1) - 1;
        (&graphs[k], &membership.epochs()[k])
    };
    let iteration = |v: &serde_json::Value| v["iteration"].as_u64().expect("an iteration");
    let name = sp.name.clone();
    let dir = temp_dir(run);
    let port = free_port();
    let common = common_args(file, run, overrides);
    let record = dir.join("traffic.jsonl");
    let mut procs = vec![env_server(
        &dir,
        &common,
        port,
        &["--monitor-every", "0", "--expect-watchers", "1"],
    )];
    procs.push(dscp_tests::deploy::watcher(
        &dir,
        run,
        &format!("tcp/127.0.0.1:{port}"),
        &record,
    ));
    for i in 0..s.n() {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(120));
    let text = std::fs::read_to_string(&record).unwrap();
    let (mut edges, mut obs, mut acts, mut relays, mut snapshots) = (0, 0, 0, 0, 0);
    let (mut local_entries, mut resends) = (0, 0);
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let key = v["key"].as_str().unwrap();
        let p = &v["payload"];
        let chunks: Vec<&str> = key.split('/').collect();
        assert_eq!(&chunks[..2], ["dscp", run], "{key}");
        assert_eq!(p["v"], 1, "{key}: schema version");
        match &chunks[2..] {
            ["edge", from, to, kind] => {
                let (from, to): (usize, usize) = (from.parse().unwrap(), to.parse().unwrap());
                let (g, _) = epoch_of(iteration(&p["msg"]));
                assert!(g.are_neighbours(from, to), "{key}: not a graph edge");
                assert_eq!(p["from"], format!("agent/{from}"), "{key}");
                let m = &p["msg"];
                assert_eq!(
                    (m["from"].as_u64(), m["to"].as_u64()),
                    (Some(from as u64), Some(to as u64)),
                    "{key}"
                );
                let body_kind = if *kind == "mix" && m["body"].get("local_mix").is_some() {
                    "local_mix"
                } else {
                    kind
                };
                assert!(m["body"].get(body_kind).is_some(), "{key}: body kind");
                if let Some(mix) = m["body"].get("local_mix") {
                    // (Under membership changes the paper's push-sum runs as the localized
                    // arithmetic with balls = components.)
                    assert!(
                        radius.is_some() || !membership.is_fixed(),
                        "{key}: a local mix in a run with the paper's push-sum on a fixed graph"
                    );
                    local_entries += 1;
                    for j in mix["ids"].as_array().unwrap() {
                        let j = j.as_u64().unwrap() as usize;
                        // The entry of ball B_j travels only between members of B_j.
                        let inside = match radius {
                            Some(r) => g.hops(from, j) <= r && g.hops(to, j) <= r,
                            None => {
                                let c = g.component(j);
                                c.contains(&from) && c.contains(&to)
                            }
                        };
                        assert!(inside, "{key}: entry {j} outside B_j (R = {radius:?})");
                    }
                }
                if m["body"].get("mix").is_some() {
                    assert!(radius.is_none(), "{key}: a global mix in a local run");
                }
                if let Some(relay) = m["body"].get("relay") {
                    relays += 1;
                    let round = relay["round"].as_u64().unwrap() as u32;
                    assert!(round >= 1 && round <= kp + kr, "{key}: round {round}");
                    for rep in relay["reports"].as_array().unwrap() {
                        let origin = rep["origin"].as_u64().unwrap() as usize;
                        // What `to` learns: rewards within kappa_p + kappa_r hops, snapshots
                        // within kappa_p hops (Assumptions 3 and 6).
                        assert!(
                            g.hops(to, origin) <= kp + kr,
                            "{key}: rewards of {origin} reach {to}"
                        );
                        if !rep["snapshot"].is_null() {
                            snapshots += 1;
                            assert!(
                                g.hops(to, origin) <= kp,
                                "{key}: the snapshot of {origin} reaches {to}"
                            );
                        }
                    }
                }
                edges += 1;
            }
            ["env", "obs", i] => {
                obs += 1;
                let (_, e) = epoch_of(iteration(&p["msg"]));
                assert!(e.is_member(i.parse().unwrap()), "{key}: to a non-member");
                assert_eq!(p["from"], "env", "{key}");
                let fields: Vec<&str> = p["msg"]
                    .as_object()
                    .unwrap()
                    .keys()
                    .map(|k| k.as_str())
                    .collect();
                let mut sorted = fields.clone();
                sorted.sort();
                assert_eq!(
                    sorted,
                    ["done", "iteration", "reward", "state", "step", "t1", "t2"],
                    "{key}: only its own state and reward"
                );
                let _: usize = i.parse().unwrap();
            }
            ["env", "act", i] => {
                acts += 1;
                assert_eq!(p["from"], format!("agent/{i}"), "{key}");
            }
            ["ctl", "go" | "stop" | "members"] => assert_eq!(p["from"], "env"),
            ["status", i] => assert_eq!(p["from"], format!("agent/{i}")),
            // Resend requests (the adaptive timer may fire in a clean run): from their own
            // process, and a targeted one names only the sender's graph neighbours (the env
            // names agents, an agent's request for an observation names nobody).
            ["resend", who] => {
                resends += 1;
                let want = &p["msg"]["want"];
                if *who == "env" {
                    assert_eq!(p["from"], "env", "{key}");
                } else {
                    let i: usize = who.parse().unwrap();
                    assert_eq!(p["from"], format!("agent/{i}"), "{key}");
                    let g = match want.is_null() {
                        true => &graphs[0],
                        false => epoch_of(iteration(want)).0,
                    };
                    for l in want["from"].as_array().into_iter().flatten() {
                        let l = l.as_u64().unwrap() as usize;
                        assert!(g.are_neighbours(i, l), "{key}: asks agent {l}");
                    }
                }
            }
            other => panic!(
                "unexpected key {key} ({other:?}): telemetry was off, nothing else may travel"
            ),
        }
    }
    println!("{name}: audited {} messages: {edges} on edges ({relays} relays, {snapshots} snapshots, {local_entries} local mixes), {obs} observations, {acts} actions, {resends} resend requests", text.lines().count());
    assert!(
        edges > 0 && relays > 0 && snapshots > 0 && obs > 0 && acts > 0,
        "the recording is incomplete"
    );
    assert_eq!(
        radius.is_some() || !membership.is_fixed(),
        local_entries > 0,
        "local mix messages recorded"
    );
    dir
}

/// Expects the process to fail within `timeout` with a log that mentions every needle.
fn expect_failure(p: &mut Proc, timeout: Duration, needles: &[&str]) {
    match p.wait_for(timeout) {
        Some(s) if !s.success() => {}
        other => panic!(
            "{} did not fail within {timeout:?} ({other:?}); log:\n{}",
            p.name,
            tail(&p.log_text(), 3000)
        ),
    }
    let log = p.log_text();
    for n in needles {
        assert!(
            log.contains(n),
            "{}: the error does not mention `{n}`:\n{}",
            p.name,
            tail(&log, 2000)
        );
    }
}

#[test]
fn an_agent_that_never_starts_is_named() {
    let _one = serial();
    let dir = temp_dir("missing");
    let port = free_port();
    let common = common_args(
        &scenario_path("paper-path-planning"),
        "missing",
        &["--iterations", "20"],
    );
    let mut env = env_server(&dir, &common, port, &["--join-timeout", "4"]);
    let mut agents: Vec<Proc> = (0..10)
        .filter(|&i| i != 4)
        .map(|i| agent(&dir, &common, port, i, &[]))
        .collect();
    expect_failure(
        &mut env,
        Duration::from_secs(20),
        &["agents [4] did not join"],
    );
    for a in &mut agents {
        expect_failure(
            a,
            Duration::from_secs(20),
            &["aborted", "agents [4] did not join"],
        );
    }
}

#[test]
fn an_agent_id_out_of_range_is_refused() {
    let dir = temp_dir("range");
    let common = common_args(&scenario_path("paper-path-planning"), "range", &[]);
    let mut a = agent(&dir, &common, free_port(), 10, &[]);
    expect_failure(
        &mut a,
        Duration::from_secs(10),
        &["agent id 10 is out of range", "10 agents"],
    );
}

#[test]
fn two_processes_with_the_same_id_are_refused() {
    let _one = serial();
    let dir = temp_dir("twins");
    let port = free_port();
    let common = common_args(
        &scenario_path("paper-path-planning"),
        "twins",
        &["--iterations", "20"],
    );
    let mut env = env_server(&dir, &common, port, &["--join-timeout", "20"]);
    let first = agent(&dir, &common, port, 3, &[]);
    assert!(
        first.wait_log("joined", Duration::from_secs(20)),
        "agent 3 did not join"
    );
    let second = agent(&dir, &common, port, 3, &[]);
    assert!(
        second.wait_log("joined", Duration::from_secs(20)),
        "the second agent 3 did not join"
    );
    let _rest: Vec<Proc> = (0..10)
        .filter(|&i| i != 3)
        .map(|i| agent(&dir, &common, port, i, &[]))
        .collect();
    expect_failure(
        &mut env,
        Duration::from_secs(30),
        &["two processes claim agent 3"],
    );
}

#[test]
fn a_scenario_mismatch_is_refused() {
    let _one = serial();
    let dir = temp_dir("mismatch");
    let port = free_port();
    let common = common_args(
        &scenario_path("paper-path-planning"),
        "mismatch",
        &["--iterations", "20"],
    );
    let other = common_args(
        &scenario_path("paper-path-planning"),
        "mismatch",
        &["--iterations", "20", "--seed", "2"],
    );
    let mut env = env_server(&dir, &common, port, &["--join-timeout", "20"]);
    let mut odd = agent(&dir, &other, port, 5, &[]);
    let _rest: Vec<Proc> = (0..10)
        .filter(|&i| i != 5)
        .map(|i| agent(&dir, &common, port, i, &[]))
        .collect();
    expect_failure(
        &mut env,
        Duration::from_secs(30),
        &["agent 5 runs scenario hash"],
    );
    expect_failure(&mut odd, Duration::from_secs(30), &["scenario hash"]);
}

/// The best DSCP variant of docs/REPRODUCTION.md (beyond the paper): the every-step
/// estimator with reward profiles under Adam at its swept step, over the network. The earlier
/// snapshots and the rewards from step 0 travel in the relays, the moments stay in each
/// agent's core, and the deployment ends bit-identical to the in-process run.
#[test]
fn the_best_variant_deployment_is_bit_identical_to_in_process() {
    let _one = serial();
    let flags = [
        "--gradient-estimator",
        "every_step",
        "--q-baseline",
        "reward_profiles:0.003",
        "--optimizer",
        "adam",
        "--step-size",
        "harmonic:300:10000",
        "--iterations",
        "200",
    ];
    let dir = deploy("paper-path-planning", "ident-es-adam", &flags);
    let results = dir.join("results");
    let mut sp = spec("paper-path-planning");
    sp.gradient_estimator = common::learn::estimator::GradientEstimator::EveryStep;
    sp.q_baseline = common::learn::q_baseline::QBaseline::RewardProfiles { rate: 0.003 };
    sp.optimizer = common::learn::optimizer::Optimizer::adam();
    sp.step_size = common::learn::schedule::StepSize::Harmonic {
        a: 300.0,
        b: 10000.0,
    };
    sp.iterations = 200;
    let mut sim = InProcess::new(Arc::new(sp.build().unwrap()));
    for _ in 0..200 {
        sim.run_iteration().unwrap();
    }
    assert!(
        final_theta_bits(&results) == theta_bits(&sim),
        "the every-step Adam deployment differs from the in-process run"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["dropped"], 0, "inputs were dropped");
}
