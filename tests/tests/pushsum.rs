//! Push-sum (eq. 10, 20): the average property (1/N) sum_i breve-theta^i_j = theta_j after
//! every iteration, and the decay of the estimation error under eta_t = a/(b+t) that
//! Theorem 2 predicts (O(log t / t)), against a constant step where it does not decay.

use common::params::Params;
use common::schedule::StepSize;
use common::sim::InProcess;
use dscp_tests::spec;
use std::sync::Arc;

#[test]
fn breve_average_equals_theta_after_every_iteration() {
    for kappa_p in [0, 2] {
        let mut sp = spec("paper-path-planning");
        sp.kappa_p = kappa_p;
        let s = Arc::new(sp.build().unwrap());
        let mut sim = InProcess::new(s.clone());
        let (n, d) = (s.n(), s.dim());
        let mut worst: f64 = 0.0;
        let mut moved: f64 = 0.0;
        for t in 1..=300 {
            sim.run_iteration().unwrap();
            let theta = sim.thetas();
            for j in 0..n {
                for k in 0..d {
                    let avg: f64 = sim
                        .agents()
                        .iter()
                        .map(|a| a.breve().row(j)[k])
                        .sum::<f64>()
                        / n as f64;
                    worst = worst.max((avg - theta.row(j)[k]).abs());
                    moved = moved.max(theta.row(j)[k].abs());
                }
            }
            assert!(
                worst < 1e-9,
                "kappa_p {kappa_p}, iteration {t}: average property off by {worst}"
            );
            // p stays positive and sums to N (W is column-stochastic).
            let p: f64 = sim.agents().iter().map(|a| a.p()).sum();
            assert!((p - n as f64).abs() < 1e-9, "sum of p = {p}");
        }
        assert!(
            moved > 0.1,
            "theta never moved ({moved}): the test would be empty"
        );
        println!("kappa_p = {kappa_p}: max |avg breve - theta| = {worst:.2e} over 300 iterations");
    }
}

/// Estimation errors at every iteration of a run with the given step size.
fn errors(step: StepSize, iterations: u64) -> Vec<f64> {
    let mut sp = spec("paper-path-planning");
    sp.step_size = step;
    let s = Arc::new(sp.build().unwrap());
    let mut sim = InProcess::new(s);
    let mut out = Vec::new();
    for _ in 0..iterations {
        let theta: Params = sim.thetas();
        sim.run_iteration().unwrap();
        out.push(sim.estimation_error(&theta));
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
    let t = 6000;
    let harmonic = errors(StepSize::Harmonic { a: 1.0, b: 100.0 }, t);
    let constant = errors(StepSize::Constant { value: 0.003 }, t);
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
