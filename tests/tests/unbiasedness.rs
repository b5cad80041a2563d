//! Lemma 2(ii): the geometric 2-horizon estimate (eq. 16-18) is unbiased for the coupled
//! policy gradient. At a fixed random theta, the mean of M estimates is compared with the
//! exact gradient over all K = N d coordinates (Hotelling's statistic on the decorrelated
//! basis, and max |z| with Bonferroni; false-alarm probability 1e-4 each). The same test must
//! reject two deliberately wrong estimators, which shows it has power.
//!
//! Scenario: tiny-line (3 agents on a line, map s -> {u, l} -> e, gamma = 0.6), where the
//! per-sample noise is small enough for the wrong estimators to be told apart.

use common::estimator::{sample_gradients, EstimatorLaw};
use common::exact::Exact;
use common::params::Params;
use common::rng::{stream, Who};
use dscp_tests::{mean_test, spec, MeanTest, Moments};
use rand::Rng;

const SAMPLES: u64 = 200_000;
const ALPHA: f64 = 1e-4;

fn random_theta(n: usize, d: usize, seed: u64) -> Params {
    let mut rng = stream(seed, Who::Graph, 99);
    let mut theta = Params::zeros(n, d);
    for v in theta.as_mut_slice() {
        *v = rng.random_range(-1.5..1.5);
    }
    theta
}

fn check(kappa_p: u32, wrong: impl Fn(f64) -> EstimatorLaw, seed: u64) -> MeanTest {
    let mut sp = spec("tiny-line");
    sp.kappa_p = kappa_p;
    let s = sp.build().unwrap();
    let theta = random_theta(s.n(), s.dim(), seed);
    let exact = Exact::new(&s).evaluate(&theta, true).gradient.unwrap();
    let law = wrong(s.gamma());
    let mut m = Moments::new(s.n() * s.dim());
    let mut rng = stream(seed, Who::Env, 1);
    for _ in 0..SAMPLES {
        let g = sample_gradients(
            &*s.env,
            &s.policy,
            kappa_p,
            s.reward_radius(),
            &s.graph,
            s.gamma(),
            &theta,
            law,
            &mut rng,
        );
        m.add(&g);
    }
    let t = mean_test(&m, exact.as_slice(), ALPHA);
    println!(
        "kappa_p = {kappa_p}, {law:?}: M = {}, K = {}, naive chi2/dof = {:.2}, max|z| = {:.2} (threshold {:.2}), \
         Hotelling = {:.1} on rank {} (threshold {:.1})",
        t.samples, t.coordinates, t.naive_chi2_per_dof, t.max_abs_z, t.max_z_threshold, t.hotelling, t.rank, t.hotelling_threshold
    );
    t
}

#[test]
fn estimator_is_unbiased_for_kappa_p_0_1_2() {
    for kappa_p in 0..=2 {
        let t = check(kappa_p, EstimatorLaw::paper, 11 + kappa_p as u64);
        assert!(
            !t.rejects(),
            "kappa_p = {kappa_p}: the paper's estimator is rejected: {t:?}"
        );
    }
}

#[test]
fn test_rejects_gamma_tau_instead_of_gamma_half_tau() {
    let t = check(
        1,
        |g| EstimatorLaw {
            q_discount: g,
            t1_offset: 0,
            baseline: 0.0,
        },
        21,
    );
    assert!(
        t.rejects(),
        "the wrong discount in eq. (16) was not detected: {t:?}"
    );
}

#[test]
fn test_rejects_t1_drawn_from_one() {
    let t = check(
        1,
        |g| EstimatorLaw {
            q_discount: g.sqrt(),
            t1_offset: 1,
            baseline: 0.0,
        },
        31,
    );
    assert!(t.rejects(), "T1 on {{1, 2, ...}} was not detected: {t:?}");
}

/// Variance reduction (beyond the paper): subtracting a constant b from Q-hat keeps the mean
/// (E[g-hat] = 0 given the state at T1) and shrinks the spread when b is near E[Q-hat].
#[test]
fn a_q_baseline_keeps_the_estimator_unbiased_and_cuts_its_variance() {
    let plain = check(1, EstimatorLaw::paper, 41);
    let with_b = check(
        1,
        |g| EstimatorLaw {
            baseline: -0.6,
            ..EstimatorLaw::paper(g)
        },
        41,
    );
    assert!(
        !with_b.rejects(),
        "the baseline made the estimator biased: {with_b:?}"
    );
    // Same draws (same seed): the baseline changes only the centring, so the spread can be compared.
    println!(
        "total variance: paper {:.4}, with baseline {:.4}",
        plain.total_variance, with_b.total_variance
    );
    assert!(
        with_b.total_variance < 0.5 * plain.total_variance,
        "the baseline did not cut the variance"
    );
}
