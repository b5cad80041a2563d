//! The baselines' building blocks: the truncated-neighbourhood indexing of the critics, the
//! TD updates (SARSA for SAC's Q, TD(0) for DPG's V) and the actor weighting
//! gamma^t (1/N) sum_{j in N^kappa_i} signal_j, checked against the episode's own trace.

use common::model::graph::Graph;
use common::run::baselines::{
    ascend_to_stationary, dpg, neighbourhood_key, sac, BaselineConfig, ExactAscent,
};
use dscp_tests::spec;
use std::sync::Arc;

fn baseline_setup() -> Arc<common::protocol::scenario::Setup> {
    let mut sp = spec("paper-path-planning");
    sp.kappa_p = 0;
    Arc::new(sp.build().unwrap())
}

#[test]
fn truncated_neighbourhood_keys() {
    let g = Graph::line(5).unwrap();
    let scope = g.k_hop(2, 1); // {1, 2, 3}
    let a = [4usize, 1, 2, 0, 7];
    let key = |v: &[usize]| neighbourhood_key(&scope, 10, |j| v[j] as u64);
    assert_eq!(key(&a), 120, "mixed radix over agents 1, 2, 3 in order");
    let mut b = a;
    b[0] = 9;
    b[4] = 9;
    assert_eq!(
        key(&b),
        key(&a),
        "agents outside N^1_2 do not enter the key"
    );
    b[3] = 5;
    assert_ne!(key(&b), key(&a), "a member's value does");
}

/// After one step from theta = 0 (uniform policies), from the trace of that step.
fn one_step(critic_is_q: bool) {
    let s = baseline_setup();
    let cfg = BaselineConfig {
        kappa: 1,
        critic_rate: 0.3,
        actor_rate: 0.7,
        episode_len: 1,
    };
    let mut m = if critic_is_q {
        sac(s.clone(), cfg)
    } else {
        dpg(s.clone(), cfg)
    };
    m.set_tracing(true);
    m.run_iteration();
    let step = m.trace().unwrap()[0].clone();
    let n = s.n();
    let mut nonzero = 0;
    for i in 0..n {
        // TD from zero tables: the first value is alpha r_i.
        let v = m.critic_value(i, &step.states, &step.actions);
        assert!(
            (v - 0.3 * step.rewards[i]).abs() < 1e-15,
            "agent {i}: critic {v}, expected alpha r_i"
        );
        // Actor: eta gamma^0 (1/N) sum_{j in N^1_i} signal_j (e_a - 1/3) on row s_i, where the
        // signal is the updated Q_j = alpha r_j (SAC) or the TD error r_j (DPG).
        let w: f64 = s
            .graph
            .k_hop(i, 1)
            .iter()
            .map(|&j| {
                if critic_is_q {
                    0.3 * step.rewards[j]
                } else {
                    step.rewards[j]
                }
            })
            .sum::<f64>()
            / n as f64;
        let (si, ai) = (step.states[i], step.actions[i]);
        for a in 0..3 {
            let expected = 0.7 * w * (if a == ai { 1.0 } else { 0.0 } - 1.0 / 3.0);
            let got = m.thetas().row(i)[si * 3 + a];
            assert!(
                (got - expected).abs() < 1e-14,
                "agent {i}, action {a}: theta {got}, expected {expected}"
            );
            nonzero += (got != 0.0) as usize;
        }
        // Nothing else moved.
        let moved = m
            .thetas()
            .row(i)
            .iter()
            .enumerate()
            .filter(|(k, x)| **x != 0.0 && k / 3 != si)
            .count();
        assert_eq!(moved, 0, "agent {i}: rows other than s_i changed");
    }
    assert!(nonzero > 0, "no update happened: the test would be empty");
}

#[test]
fn sac_critic_and_actor_follow_the_formulas() {
    one_step(true);
}

#[test]
fn dpg_critic_and_actor_follow_the_formulas() {
    one_step(false);
}

#[test]
fn exact_ascent_increases_j() {
    let s = spec("paper-path-planning").build().unwrap();
    let mut r = ExactAscent::new(&s, 1.0);
    let (j0, g0) = r.run_iteration();
    let mut last = j0;
    for _ in 0..20 {
        let (j, _) = r.run_iteration();
        assert!(j > last - 1e-12, "exact ascent went down: {last} -> {j}");
        last = j;
    }
    assert!(
        (j0 - -2.594085).abs() < 1e-6 && g0 > 0.0 && last > j0 + 0.01,
        "J {j0} -> {last}"
    );
}

#[test]
fn armijo_ascent_starts_where_it_is_told() {
    // `dscp optimum --from`: the ascent continues from a given theta. From 20 plain steps
    // of exact ascent it never goes below where it started, and from its own stopping point
    // it takes no step at all (the gradient there is already below tol).
    let s = spec("paper-path-planning").build().unwrap();
    let mut r = ExactAscent::new(&s, 1.0);
    for _ in 0..20 {
        r.run_iteration();
    }
    let start = r.theta.clone();
    let j_start = common::learn::exact::objective(s.problem(), &start);
    let tol = 2e-2;
    let found = ascend_to_stationary(&s, start, tol, 16.0, 10_000, |_, _, _, _| {});
    assert!(
        found.converged,
        "grad norm {} after {} steps",
        found.grad_norm, found.steps
    );
    assert!(
        found.objective >= j_start,
        "{j_start} -> {}",
        found.objective
    );
    let again = ascend_to_stationary(&s, found.theta.clone(), tol, 16.0, 10_000, |_, _, _, _| {});
    assert_eq!((again.steps, again.evaluations), (0, 1));
    assert_eq!(again.objective, found.objective);
}
