//! Determinism and replay: the same seed gives bit-identical final theta; a run resumed from
//! checkpoints (serialised to JSON and back) at iteration t ends bit-identical to the
//! uninterrupted run; moving every message through JSON changes no bit; a different seed
//! gives a different run.

use common::protocol::agent::AgentCheckpoint;
use common::protocol::scenario::Setup;
use common::run::sim::{InProcess, Transport};
use dscp_tests::{spec, theta_bits};
use std::sync::Arc;

fn run(s: &Arc<Setup>, iterations: u64, transport: Transport) -> InProcess {
    let mut sim = InProcess::new(s.clone());
    sim.set_transport(transport);
    for _ in 0..iterations {
        sim.run_iteration().unwrap();
    }
    assert_eq!(sim.stats().dropped, 0, "{:?}", sim.stats().drop_reasons);
    sim
}

fn setup_with(name: &str, kappa_p: u32, seed: u64) -> Arc<Setup> {
    let mut sp = spec(name);
    sp.kappa_p = kappa_p;
    sp.seed = seed;
    Arc::new(sp.build().unwrap())
}

#[test]
fn same_seed_same_bits() {
    for kappa_p in [0, 1, 2] {
        let s = setup_with("paper-path-planning", kappa_p, 7);
        let a = run(&s, 300, Transport::Direct);
        let b = run(&s, 300, Transport::Direct);
        assert_eq!(theta_bits(&a), theta_bits(&b), "kappa_p = {kappa_p}");
        let other = run(
            &setup_with("paper-path-planning", kappa_p, 8),
            300,
            Transport::Direct,
        );
        assert_ne!(
            theta_bits(&a),
            theta_bits(&other),
            "kappa_p = {kappa_p}: the seed had no effect"
        );
    }
}

#[test]
fn json_transport_changes_no_bit() {
    for (name, kappa_p) in [("paper-path-planning", 2), ("power-control", 1)] {
        let s = setup_with(name, kappa_p, 3);
        let direct = run(&s, 150, Transport::Direct);
        let json = run(&s, 150, Transport::Json);
        assert_eq!(theta_bits(&direct), theta_bits(&json), "{name}");
        assert!(json.stats().bytes > 0);
    }
}

#[test]
fn replay_from_checkpoints_is_bit_identical() {
    for (name, kappa_p) in [("paper-path-planning", 2), ("power-control", 1)] {
        let s = setup_with(name, kappa_p, 5);
        let full = run(&s, 300, Transport::Direct);
        let mut first = run(&s, 137, Transport::Direct);
        let saved = serde_json::to_string(&first.checkpoints()).unwrap();
        // Keep running the original past the checkpoint; the restored copy must not care.
        first.run_iteration().unwrap();
        let restored: Vec<AgentCheckpoint> = serde_json::from_str(&saved).unwrap();
        assert!(restored
            .iter()
            .all(|c| c.completed == 137 && c.scenario_hash == s.hash));
        let mut resumed = InProcess::restore(s.clone(), restored).unwrap();
        while resumed.completed() < 300 {
            resumed.run_iteration().unwrap();
        }
        assert_eq!(
            theta_bits(&resumed),
            theta_bits(&full),
            "{name}: resumed run differs"
        );
        // The estimates and push-sum state agree too.
        for (a, b) in resumed.agents().iter().zip(full.agents()) {
            assert_eq!(a.push_sum().durable(), b.push_sum().durable());
        }
    }
}

#[test]
fn delivery_order_changes_no_bit() {
    for kappa_p in [0, 2] {
        let s = setup_with("paper-path-planning", kappa_p, 9);
        let fifo = run(&s, 200, Transport::Direct);
        for order_seed in [1, 2, 3] {
            let mut sim = InProcess::new(s.clone());
            sim.set_reorder(Some(order_seed));
            for _ in 0..200 {
                sim.run_iteration().unwrap();
            }
            assert_eq!(sim.stats().dropped, 0, "{:?}", sim.stats().drop_reasons);
            assert_eq!(
                theta_bits(&sim),
                theta_bits(&fifo),
                "kappa_p = {kappa_p}, delivery order {order_seed}"
            );
        }
    }
}

/// The every-step estimator with reward profiles under Adam (beyond the paper): resumed from
/// JSON checkpoints (the optimizer's moments and the baseline's means in them), its messages
/// through JSON (the earlier snapshots in the relays) and delivered out of order, it ends
/// bit-identical to the plain run.
#[test]
fn every_step_adam_is_deterministic_and_resumable() {
    let mut sp = spec("paper-path-planning");
    sp.seed = 5;
    sp.gradient_estimator = common::learn::estimator::GradientEstimator::EveryStep;
    sp.q_baseline = common::learn::q_baseline::QBaseline::RewardProfiles { rate: 0.003 };
    sp.optimizer = common::learn::optimizer::Optimizer::adam();
    sp.step_size = common::learn::schedule::StepSize::Constant { value: 0.01 };
    let s = Arc::new(sp.build().unwrap());
    let full = run(&s, 200, Transport::Direct);
    let first = run(&s, 77, Transport::Direct);
    let saved = serde_json::to_string(&first.checkpoints()).unwrap();
    assert!(
        saved.contains("\"optimizer\""),
        "no moments in the checkpoint"
    );
    let restored: Vec<AgentCheckpoint> = serde_json::from_str(&saved).unwrap();
    let mut resumed = InProcess::restore(s.clone(), restored).unwrap();
    while resumed.completed() < 200 {
        resumed.run_iteration().unwrap();
    }
    assert_eq!(
        theta_bits(&resumed),
        theta_bits(&full),
        "resumed run differs"
    );
    let json = run(&s, 200, Transport::Json);
    assert_eq!(
        theta_bits(&json),
        theta_bits(&full),
        "JSON transport changed a bit"
    );
    let mut sim = InProcess::new(s.clone());
    sim.set_reorder(Some(4));
    for _ in 0..200 {
        sim.run_iteration().unwrap();
    }
    assert_eq!(sim.stats().dropped, 0, "{:?}", sim.stats().drop_reasons);
    assert_eq!(
        theta_bits(&sim),
        theta_bits(&full),
        "delivery order changed a bit"
    );
    // And it is not the paper's run.
    let paper = run(
        &setup_with("paper-path-planning", 2, 5),
        200,
        Transport::Direct,
    );
    assert_ne!(theta_bits(&paper), theta_bits(&full));
}
