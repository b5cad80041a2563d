//! The exact evaluator (scenarios.md section 5): reference figures, its gradient against
//! central finite differences, and J against independent Monte Carlo rollouts of the
//! simulator (which uses the environment's reward directly, not the evaluator's algebra).

use common::learn::estimator::{env_step, initial_states};
use common::learn::exact::Exact;
use common::model::params::Params;
use common::model::rng::{categorical, stream, Who};
use common::protocol::scenario::Setup;
use dscp_tests::{setup, spec};

fn random_theta(s: &Setup, scale: f64, seed: u64) -> Params {
    Params::uniform(s.n(), s.dim(), scale, &mut stream(seed, Who::Graph, 7))
}

#[test]
fn j_at_zero_matches_the_reference() {
    let s = setup("paper-path-planning");
    let j = Exact::new(s.problem()).objective(&Params::zeros(s.n(), s.dim()));
    assert!((j - -2.594085).abs() < 5e-7, "J(0) = {j}");
    // Uniform policies: kappa_p does not matter.
    for kappa_p in [0, 1] {
        let mut sp = spec("paper-path-planning");
        sp.kappa_p = kappa_p;
        let s = sp.build().unwrap();
        let j2 = Exact::new(s.problem()).objective(&Params::zeros(s.n(), s.dim()));
        assert!((j2 - j).abs() < 1e-12, "kappa_p = {kappa_p}: {j2}");
    }
}

#[test]
fn rushing_upper_edges_matches_the_reference() {
    let s = setup("paper-path-planning");
    let mut theta = Params::zeros(s.n(), s.dim());
    for i in 0..s.n() {
        for st in 0..13 {
            theta.row_mut(i)[st * 3 + 1] = 12.0;
        }
    }
    let j = Exact::new(s.problem()).objective(&theta);
    assert!((j - -1.541).abs() < 5e-4, "J(rush) = {j}");
    assert!(
        j < -0.5 * (1.0 + 0.9 + 0.81),
        "above the zero-collision bound: {j}"
    );
}

fn check_gradient(name: &str, kappa_p: u32, coords: usize) {
    let mut sp = spec(name);
    sp.kappa_p = kappa_p;
    let s = sp.build().unwrap();
    let theta = random_theta(&s, 1.0, 5 + kappa_p as u64);
    let ex = Exact::new(s.problem());
    let grad = ex.evaluate(&theta, true).gradient.unwrap();
    let k_total = s.n() * s.dim();
    let step = (k_total / coords).max(1);
    let h = 1e-5;
    let mut worst: f64 = 0.0;
    for k in (0..k_total).step_by(step) {
        let mut tp = theta.clone();
        tp.as_mut_slice()[k] += h;
        let mut tm = theta.clone();
        tm.as_mut_slice()[k] -= h;
        let fd = (ex.objective(&tp) - ex.objective(&tm)) / (2.0 * h);
        worst = worst.max((fd - grad.as_slice()[k]).abs());
    }
    println!("{name}, kappa_p = {kappa_p}: max |analytic - central difference| = {worst:.2e} over {} coordinates", k_total.div_ceil(step));
    assert!(
        worst < 1e-6,
        "{name}, kappa_p = {kappa_p}: gradient off by {worst}"
    );
}

#[test]
fn gradient_matches_finite_differences_path_planning() {
    for kappa_p in 0..=2 {
        check_gradient("paper-path-planning", kappa_p, 390);
        check_gradient("tiny-line", kappa_p, 36);
    }
}

#[test]
fn gradient_matches_finite_differences_power_control() {
    check_gradient("power-control", 1, 40);
}

/// Discounted return (1/N) sum_i sum_t gamma^t r_{i,t} of rollouts under theta.
fn monte_carlo(s: &Setup, theta: &Params, rollouts: usize, seed: u64) -> (f64, f64) {
    let env = &*s.env;
    let n = s.n();
    let na = env.n_actions();
    let tables: Vec<Vec<f64>> = (0..n).map(|j| s.policy.table(j, theta)).collect();
    let steps = ((1e-12f64).ln() / s.gamma().ln()).ceil() as usize;
    let mut rng = stream(seed, Who::Env, 0);
    let (mut sum, mut sq) = (0.0, 0.0);
    let (mut rewards, mut next, mut local) = (Vec::new(), Vec::new(), Vec::new());
    let mut actions = vec![0; n];
    for _ in 0..rollouts {
        let mut states = initial_states(env, &mut rng);
        let (mut ret, mut disc) = (0.0, 1.0);
        for _ in 0..steps {
            for j in 0..n {
                actions[j] =
                    categorical(&mut rng, &tables[j][states[j] * na..(states[j] + 1) * na]);
            }
            env_step(
                env,
                &states,
                &actions,
                &mut rng,
                &mut rewards,
                &mut next,
                &mut local,
            );
            ret += disc * rewards.iter().sum::<f64>() / n as f64;
            disc *= s.gamma();
            std::mem::swap(&mut states, &mut next);
        }
        sum += ret;
        sq += ret * ret;
    }
    let m = rollouts as f64;
    let mean = sum / m;
    (mean, ((sq / m - mean * mean) / (m - 1.0)).sqrt())
}

#[test]
fn exact_j_agrees_with_monte_carlo() {
    for (name, scale) in [
        ("paper-path-planning", 2.0),
        ("power-control", 1.5),
        ("tiny-line", 2.0),
    ] {
        let s = setup(name);
        let theta = random_theta(&s, scale, 3);
        let exact = Exact::new(s.problem()).objective(&theta);
        let (mean, se) = monte_carlo(&s, &theta, 20_000, 17);
        let z = (mean - exact) / se;
        println!("{name}: exact J = {exact:.6}, Monte Carlo {mean:.6} +- {se:.6} (z = {z:.2})");
        // |z| < 4.4: false alarm about 1e-5 per scenario.
        assert!(
            z.abs() < 4.4,
            "{name}: exact {exact} vs Monte Carlo {mean} +- {se}"
        );
        assert!(
            se < 0.01 * exact.abs().max(0.1),
            "{name}: the Monte Carlo check is too weak (se {se})"
        );
    }
}
