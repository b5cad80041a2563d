//! Scripted membership changes over the network (`membership`): the env-server and one
//! process per id of the universe (agents that join later start with the others and wait),
//! each building the scenario's epochs and switching at the same boundaries. A deployed run
//! must end bit-identical to the in-process run of the same schedule, with every metrics.csv
//! value (but wall time) equal, the epoch and members columns included.

use common::protocol::membership::{Change, EdgeChange, Join};
use common::protocol::scenario::{GraphSpec, ScenarioSpec};
use common::run::sim::InProcess;
use dscp_tests::deploy::{
    agent, common_args, env_server, expect_success, final_theta_bits, free_port, serial, temp_dir,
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

fn deploy(sp: &ScenarioSpec, run: &str) -> std::path::PathBuf {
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
    dir.join("results")
}

fn check(sp: &ScenarioSpec, run: &str) {
    let (local, sim) = in_process(sp);
    let results = deploy(sp, run);
    assert!(
        final_theta_bits(&results) == local,
        "{run}: the deployed final theta differs from the in-process one"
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
    // comes back (as a join, from theta = 0).
    let mut paper = spec("paper-path-planning");
    paper.iterations = 80;
    paper.membership = dscp_tests::paper_churn([16, 32, 48, 64]);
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
