//! Push-sum (eq. 10, 20): the average property (1/N) sum_i breve-theta^i_j = theta_j after
//! every iteration, and the decay of the estimation error under eta_t = a/(b+t) that
//! Theorem 2 predicts (O(log t / t)), against a constant step where it does not decay.

use common::learn::schedule::StepSize;
use common::model::graph::Graph;
use common::model::params::Params;
use common::protocol::estimates::EstimatesSpec;
use common::protocol::scenario::{GraphSpec, ScenarioSpec};
use common::run::sim::InProcess;
use dscp_tests::spec;
use std::sync::Arc;

/// A scenario with the localized push-sum of radius R (None: 2 kappa_p).
fn local(mut sp: ScenarioSpec, radius: Option<u32>) -> ScenarioSpec {
    sp.estimates = EstimatesSpec::LocalPushSum { radius };
    sp
}

/// The push-sum invariant of every ball after every iteration: for each j,
/// (1/|B_j|) sum_{i in B_j} breve-theta^i_j = theta_j and sum_{i in B_j} p^(j)_i = |B_j|, where
/// B_j = the agents that hold row j (all N for the paper's push-sum, N^R_j for the local one).
fn check_ball_averages(name: &str, sp: ScenarioSpec, iterations: u64) {
    let s = Arc::new(sp.build().unwrap());
    let mut sim = InProcess::new(s.clone());
    let (n, d) = (s.n(), s.dim());
    let radius = s.spec.estimates.radius(s.spec.kappa_p);
    let mut worst: f64 = 0.0;
    let mut moved: f64 = 0.0;
    for t in 1..=iterations {
        sim.run_iteration().unwrap();
        let theta = sim.thetas();
        for j in 0..n {
            let holders: Vec<_> = sim
                .agents()
                .iter()
                .filter(|a| a.push_sum().breve().get(j).is_some())
                .collect();
            let ball: Vec<usize> = holders.iter().map(|a| a.id()).collect();
            let expected = match radius {
                None => (0..n).collect(),
                Some(r) => s.graph.k_hop(j, r),
            };
            assert_eq!(ball, expected, "{name}: the agents holding row {j}");
            let size = ball.len() as f64;
            for k in 0..d {
                let avg: f64 = holders
                    .iter()
                    .map(|a| a.push_sum().breve().get(j).unwrap()[k])
                    .sum::<f64>()
                    / size;
                worst = worst.max((avg - theta.row(j)[k]).abs());
                moved = moved.max(theta.row(j)[k].abs());
            }
            // p^(j) stays positive and sums to |B_j| (W^(j) is column-stochastic on B_j).
            let p: f64 = holders
                .iter()
                .map(|a| a.push_sum().weight(j).unwrap())
                .sum();
            assert!(
                (p - size).abs() < 1e-9,
                "{name}: sum of p^({j}) = {p}, |B_j| = {size}"
            );
        }
        assert!(
            worst < 1e-9,
            "{name}, iteration {t}: ball average off by {worst}"
        );
    }
    assert!(
        moved > 0.1,
        "{name}: theta never moved ({moved}): the test would be empty"
    );
    println!(
        "{name}: max |ball average of breve - theta| = {worst:.2e} over {iterations} iterations"
    );
}

#[test]
fn breve_average_equals_theta_after_every_iteration() {
    for kappa_p in [0, 2] {
        let mut sp = spec("paper-path-planning");
        sp.kappa_p = kappa_p;
        sp.kappa_r = 1;
        check_ball_averages(&format!("paper, global, kappa_p = {kappa_p}"), sp, 300);
    }
}

#[test]
fn local_ball_averages_equal_theta_on_a_ring_and_a_random_geometric_graph() {
    let mut ring = spec("ring-20");
    ring.kappa_p = 1;
    check_ball_averages("ring-20, local, R = 2", local(ring.clone(), None), 300);
    check_ball_averages("ring-20, local, R = 3", local(ring, Some(3)), 300);
    let mut rgg = spec("ring-20");
    rgg.graph = GraphSpec::RandomGeometric {
        n: 40,
        radius: 0.25,
        seed: 3,
        bridge: false,
    };
    let g = rgg.build().unwrap();
    println!(
        "random geometric graph: N = 40, {} edges, diameter {}",
        g.graph.edges().len(),
        g.graph.diameter()
    );
    check_ball_averages(
        "random geometric N = 40, local, R = 4",
        local(rgg, None),
        200,
    );
}

/// Where every ball is the whole graph (the paper scenario: diameter 3 <= 2 kappa_p = 4),
/// the local push-sum does the paper's arithmetic in the same order: bit-identical.
#[test]
fn local_push_sum_with_whole_graph_balls_is_bit_identical_to_the_paper() {
    let sp = spec("paper-path-planning");
    let bits = |sp: ScenarioSpec| {
        let s = Arc::new(sp.build().unwrap());
        let mut sim = InProcess::new(s.clone());
        for _ in 0..1000 {
            sim.run_iteration().unwrap();
        }
        let est: Vec<u64> = sim
            .agents()
            .iter()
            .flat_map(|a| {
                a.estimates()
                    .as_slice()
                    .iter()
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            })
            .collect();
        let theta: Vec<u64> = sim
            .thetas()
            .as_slice()
            .iter()
            .map(|x| x.to_bits())
            .collect();
        (theta, est)
    };
    assert_eq!(Graph::prism(5).unwrap().diameter(), 3);
    let (tg, eg) = bits(sp.clone());
    let (tl, el) = bits(local(sp, None));
    assert!(tg.iter().any(|&b| b != 0), "theta moved");
    assert_eq!(tg, tl, "theta after 1000 iterations");
    assert_eq!(eg, el, "estimates after 1000 iterations");
}

/// Estimation errors (over the pairs held) at every iteration of a run with the given step.
fn errors(mut sp: ScenarioSpec, step: StepSize, iterations: u64) -> Vec<f64> {
    sp.step_size = step;
    let s = Arc::new(sp.build().unwrap());
    let mut sim = InProcess::new(s);
    let mut out = Vec::new();
    for _ in 0..iterations {
        let theta: Params = sim.thetas();
        sim.run_iteration().unwrap();
        out.push(sim.estimation_error(&theta).held);
    }
    out
}

/// Least-squares slope of log(mean error of a window) against log(window centre).
fn log_log_slope(err: &[f64], from: usize) -> f64 {
    let mut pts = Vec::new();
    let mut start = from;
    while start < err.len() {
        let end = (start * 3 / 2).min(err.len());
        let mean = err[start..end].iter().sum::<f64>() / (end - start) as f64;
        pts.push((((start + end) as f64 / 2.0).ln(), mean.ln()));
        start = end;
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    sxy / sxx
}

#[test]
fn estimation_error_decays_like_log_t_over_t() {
    decays("paper, global", spec("paper-path-planning"));
}

#[test]
fn local_estimation_error_decays_like_log_t_over_t() {
    decays("ring-20, local R = 4", local(spec("ring-20"), None));
}

fn decays(name: &str, sp: ScenarioSpec) {
    println!("{name}:");
    let t = 6000;
    let harmonic = errors(sp.clone(), StepSize::Harmonic { a: 1.0, b: 100.0 }, t);
    let constant = errors(sp, StepSize::Constant { value: 0.003 }, t);
    let slope_h = log_log_slope(&harmonic, 200);
    let slope_c = log_log_slope(&constant, 200);
    // log t / t has local slope -1 + 1/ln t, about -0.88 here.
    println!("log-log slope of the estimation error: harmonic {slope_h:.3}, constant {slope_c:.3}");
    assert!(
        slope_h < -0.7 && slope_h > -1.3,
        "eta = a/(b+t): slope {slope_h}, expected about -0.9"
    );
    assert!(
        slope_c > -0.3,
        "constant eta: the error should not decay (slope {slope_c})"
    );
    // error(t) t / log t stays bounded: late windows are no larger than early ones.
    let ratio = |e: &[f64], a: usize, b: usize| {
        (a..b)
            .map(|k| e[k] * (k + 1) as f64 / ((k + 1) as f64).ln())
            .sum::<f64>()
            / (b - a) as f64
    };
    let (early, late) = (
        ratio(&harmonic, 500, 1000),
        ratio(&harmonic, t as usize - 500, t as usize),
    );
    println!("err t / ln t: iterations 500-1000 {early:.4}, last 500 {late:.4}");
    assert!(
        late < 2.0 * early,
        "err t / log t grew from {early} to {late}"
    );
}
