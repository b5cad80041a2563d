//! Lemma 2(ii): the geometric 2-horizon estimate (eq. 16-18) is unbiased for the coupled
//! policy gradient. At a fixed random theta, the mean of M estimates is compared with the
//! exact gradient over all K = N d coordinates (Hotelling's statistic on the decorrelated
//! basis, and max |z| with Bonferroni; false-alarm probability 1e-4 each). The same test must
//! reject two deliberately wrong estimators, which shows it has power.
//!
//! Scenario: tiny-line (3 agents on a line, map s -> {u, l} -> e, gamma = 0.6), where the
//! per-sample noise is small enough for the wrong estimators to be told apart.

use common::learn::estimator::Subtract;
use common::learn::estimator::{EstimatorLaw, SampleBaseline, Sampler};
use common::learn::exact::Exact;
use common::learn::q_baseline::{Baseline, QBaseline};
use common::model::features::FeatureSpec;
use common::model::params::Params;
use common::model::rng::{stream, Who};
use common::protocol::scenario::{EnvSpec, ScenarioSpec};
use dscp_tests::{as_tables, mean_test, spec, MeanTest, Moments};

const SAMPLES: u64 = 200_000;
const ALPHA: f64 = 1e-4;
/// Fewer for the every-step estimator: each sample costs about T1 + 1 times more, and its
/// spread is smaller (the wrong estimators are still rejected many times over).
const EVERY_STEP_SAMPLES: u64 = 50_000;

/// A shipped scenario, or one of the policy classes over features: `NAME+MAP` (a map the
/// environment names), `tiny-line+masked` (tiny-line as tables, agent 1 without action 2,
/// over a dense random 4 x 3 feature matrix of each agent), `tiny-line+actions` (the same
/// with action features: a 4 x 6 matrix, 2 features for each of the 3 actions).
fn spec_of(scenario: &str) -> ScenarioSpec {
    match scenario.split_once('+') {
        None => spec(scenario),
        Some((name, variant @ ("masked" | "actions"))) => {
            let per_action = variant == "actions";
            let f = if per_action { 6 } else { 3 };
            let mut sp = as_tables(name);
            let EnvSpec::Tabular(t) = &mut sp.environment else {
                unreachable!()
            };
            if t.agents.is_empty() {
                t.agents = vec![Default::default(); 3]; // the shared tables, agent by agent
            }
            t.agents[1].valid_actions = Some(vec![0, 1]);
            let mut rng = stream(7, Who::Graph, 7);
            let m = Params::uniform(t.n_states * 3, f, 1.0, &mut rng);
            let matrices = (0..3)
                .map(|j| {
                    (0..t.n_states)
                        .map(|s| m.row(j * t.n_states + s).to_vec())
                        .collect()
                })
                .collect();
            sp.features = FeatureSpec::Matrices(matrices);
            sp.action_features = per_action;
            sp
        }
        Some((name, map)) => {
            let mut sp = spec(name);
            sp.features = FeatureSpec::named(map);
            sp
        }
    }
}

fn random_theta(n: usize, d: usize, seed: u64) -> Params {
    Params::uniform(n, d, 1.5, &mut stream(seed, Who::Graph, 99))
}

fn check(kappa_p: u32, wrong: impl Fn(f64) -> EstimatorLaw, seed: u64) -> MeanTest {
    check_with(
        "tiny-line",
        kappa_p,
        wrong,
        &mut |_, _, _, _, _| Subtract::Same(0.0),
        seed,
        SAMPLES,
        None,
    )
}

/// The mean test of `samples` estimates at a random theta, with a baseline, over the
/// coordinates `coords` of the N d (all when None).
#[allow(clippy::too_many_arguments)]
fn check_with(
    scenario: &str,
    kappa_p: u32,
    wrong: impl Fn(f64) -> EstimatorLaw,
    baseline: &mut SampleBaseline,
    seed: u64,
    samples: u64,
    coords: Option<std::ops::Range<usize>>,
) -> MeanTest {
    mean_test_of(scenario, kappa_p, seed, samples, coords, |s, theta, rng| {
        s.gradients(theta, wrong(s.gamma), baseline, rng)
    })
}

/// The mean test of `samples` draws of `draw` at a random theta (seeded by `seed`) against
/// the exact gradient, over `coords` of the N d (all when None).
fn mean_test_of(
    scenario: &str,
    kappa_p: u32,
    seed: u64,
    samples: u64,
    coords: Option<std::ops::Range<usize>>,
    mut draw: impl FnMut(&Sampler, &Params, &mut common::model::rng::Stream) -> Vec<f64>,
) -> MeanTest {
    let mut sp = spec_of(scenario);
    sp.kappa_p = kappa_p;
    let s = sp.build().unwrap();
    let theta = random_theta(s.n(), s.dim(), seed);
    let exact = Exact::new(s.problem())
        .evaluate(&theta, true)
        .gradient
        .unwrap();
    let coords = coords.unwrap_or(0..s.n() * s.dim());
    let sampler = Sampler::of(s.problem());
    let mut m = Moments::new(coords.len());
    let mut rng = stream(seed, Who::Env, 1);
    for _ in 0..samples {
        let g = draw(&sampler, &theta, &mut rng);
        m.add(&g[coords.clone()]);
    }
    let t = mean_test(&m, &exact.as_slice()[coords], ALPHA);
    println!(
        "{scenario}, kappa_p = {kappa_p}: M = {}, K = {}, naive chi2/dof = {:.2}, max|z| = {:.2} (threshold {:.2}), \
         Hotelling = {:.1} on rank {} (threshold {:.1}), total variance {:.4}",
        t.samples, t.coordinates, t.naive_chi2_per_dof, t.max_abs_z, t.max_z_threshold, t.hotelling, t.rank, t.hotelling_threshold, t.total_variance
    );
    t
}

/// Agent-by-agent baselines of `kind`, learnt online from the samples by the agent core's
/// own code (`Baseline::take`).
fn learnt(scenario: &str, kappa_p: u32, kind: QBaseline) -> Vec<Baseline> {
    let mut sp = spec_of(scenario);
    sp.kappa_p = kappa_p;
    let s = sp.build().unwrap();
    (0..s.n())
        .map(|i| Baseline::new(kind, s.baseline_shape(i)))
        .collect()
}

const LEARNT: [QBaseline; 3] = [
    QBaseline::StateValues { rate: 0.01 },
    QBaseline::ActionValues { rate: 0.01 },
    QBaseline::RewardProfiles { rate: 0.01 },
];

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
    let with_b = check_with(
        "tiny-line",
        1,
        EstimatorLaw::paper,
        &mut |_, _, _, _, _| Subtract::Same(-0.6),
        41,
        SAMPLES,
        None,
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

/// The learnt baselines (beyond the paper; common/src/learn/q_baseline.rs) keep the mean (they read
/// the states at T1 and T2, and term j's the actions other than a_j) and cut the spread, for
/// every kappa_p.
#[test]
fn learnt_baselines_keep_the_estimator_unbiased_and_cut_its_variance() {
    for kappa_p in 0..=2 {
        let seed = 51 + kappa_p as u64;
        let plain = check(kappa_p, EstimatorLaw::paper, seed);
        for kind in LEARNT {
            let mut b = learnt("tiny-line", kappa_p, kind);
            let with_b = check_with(
                "tiny-line",
                kappa_p,
                EstimatorLaw::paper,
                &mut |i, q, snap, scope, rewards| b[i].take(q, snap, scope, rewards),
                seed,
                SAMPLES,
                None,
            );
            assert!(
                !with_b.rejects(),
                "kappa_p = {kappa_p}: {kind:?} made the estimator biased: {with_b:?}"
            );
            println!(
                "kappa_p = {kappa_p}: total variance: paper {:.4}, {kind:?} {:.4} ({:.2}x less)",
                plain.total_variance,
                with_b.total_variance,
                plain.total_variance / with_b.total_variance
            );
            assert!(
                with_b.total_variance < 0.5 * plain.total_variance,
                "kappa_p = {kappa_p}: {kind:?} did not halve the variance"
            );
        }
    }
}

/// The test has power against a baseline that reads agent i's own action at T1 (learnt the
/// same way, per (s_i, a_i)): it cancels part of the gradient.
#[test]
fn test_rejects_a_baseline_that_reads_the_actions() {
    let sp = spec("tiny-line");
    let s = sp.build().unwrap();
    let (na, ns) = (s.policy.n_actions(), s.policy.n_states());
    let mut means = vec![vec![0.0; ns * na]; s.n()];
    let t = check_with(
        "tiny-line",
        1,
        EstimatorLaw::paper,
        &mut |i, q, snap, _, _| {
            let &(_, si, ai) = snap.iter().find(|e| e.0 == i).unwrap();
            let m = &mut means[i][si * na + ai];
            let b = *m;
            *m += 0.01 * (q - *m);
            Subtract::Same(b)
        },
        61,
        SAMPLES,
        None,
    );
    assert!(
        t.rejects(),
        "a baseline that reads a_(i,T1) was not detected: {t:?}"
    );
}

/// A spot check on the paper scenario (kappa_p = 2): agent 0's and agent 7's coordinates of
/// each learnt baseline's estimate against the exact gradient at a random theta.
#[test]
fn the_learnt_baselines_are_unbiased_on_the_paper_scenario() {
    let d = spec("paper-path-planning").build().unwrap().dim();
    for kind in LEARNT {
        let mut b = learnt("paper-path-planning", 2, kind);
        for agent in [0, 7] {
            let t = check_with(
                "paper-path-planning",
                2,
                EstimatorLaw::paper,
                &mut |i, q, snap, scope, rewards| b[i].take(q, snap, scope, rewards),
                71 + agent as u64,
                40_000,
                Some(agent * d..(agent + 1) * d),
            );
            assert!(
                !t.rejects(),
                "{kind:?}, agent {agent}: biased on the paper scenario: {t:?}"
            );
        }
    }
}

/// The mean test of `samples` every-step estimates (beyond the paper,
/// `every_step_gradient`) at a random theta, with agent-by-agent baselines of `kind` learnt
/// online (`Baseline::take_every_step`, the agent core's own code), over `coords` (all when
/// None).
fn check_every_step(
    scenario: &str,
    kappa_p: u32,
    law: impl Fn(f64) -> EstimatorLaw,
    kind: QBaseline,
    seed: u64,
    samples: u64,
    coords: Option<std::ops::Range<usize>>,
) -> MeanTest {
    let mut b = learnt(scenario, kappa_p, kind);
    println!("every step with {kind:?}:");
    mean_test_of(scenario, kappa_p, seed, samples, coords, |s, theta, rng| {
        s.every_step_gradients(
            theta,
            law(s.gamma),
            &mut |i, q, snaps, scope, rewards, h| {
                b[i].take_every_step(q, snaps, scope, rewards, h.t2)
            },
            rng,
        )
    })
}

/// The every-step estimator (beyond the paper) is unbiased for kappa_p = 0, 1, 2, alone and
/// with each learnt baseline evaluated at every tau, and uses the same episodes with less
/// spread than eq. (18).
#[test]
fn every_step_estimator_is_unbiased_with_and_without_baselines() {
    for kappa_p in 0..=2 {
        let seed = 81 + kappa_p as u64;
        let paper = check(kappa_p, EstimatorLaw::paper, seed);
        for kind in [QBaseline::None].into_iter().chain(LEARNT) {
            let t = check_every_step(
                "tiny-line",
                kappa_p,
                EstimatorLaw::paper,
                kind,
                seed,
                EVERY_STEP_SAMPLES,
                None,
            );
            assert!(
                !t.rejects(),
                "kappa_p = {kappa_p}: the every-step estimator with {kind:?} is rejected: {t:?}"
            );
            println!(
                "kappa_p = {kappa_p}: total variance: eq. (18) {:.4}, every step with {kind:?} {:.4} ({:.2}x less)",
                paper.total_variance,
                t.total_variance,
                paper.total_variance / t.total_variance
            );
            assert!(
                t.total_variance < paper.total_variance,
                "kappa_p = {kappa_p}: every step with {kind:?} did not cut the variance"
            );
        }
    }
}

/// The every-step test has power: T1 drawn from 1 (a shifted start) and the wrong discount
/// of eq. (16) are both rejected.
#[test]
fn every_step_test_rejects_wrong_estimators() {
    let shifted = check_every_step(
        "tiny-line",
        1,
        |g| EstimatorLaw {
            q_discount: g.sqrt(),
            t1_offset: 1,
        },
        QBaseline::None,
        91,
        EVERY_STEP_SAMPLES / 2,
        None,
    );
    assert!(
        shifted.rejects(),
        "every step with T1 on {{1, 2, ...}} was not detected: {shifted:?}"
    );
    let discount = check_every_step(
        "tiny-line",
        1,
        |g| EstimatorLaw {
            q_discount: g,
            t1_offset: 0,
        },
        QBaseline::None,
        92,
        EVERY_STEP_SAMPLES / 2,
        None,
    );
    assert!(
        discount.rejects(),
        "every step with gamma^tau in eq. (16) was not detected: {discount:?}"
    );
}

/// A spot check on the paper scenario (kappa_p = 2): agents 0 and 7, the every-step
/// estimator with reward profiles (the variant of docs/REPRODUCTION.md).
#[test]
fn the_every_step_estimator_is_unbiased_on_the_paper_scenario() {
    let d = spec("paper-path-planning").build().unwrap().dim();
    for agent in [0, 7] {
        let t = check_every_step(
            "paper-path-planning",
            2,
            EstimatorLaw::paper,
            QBaseline::RewardProfiles { rate: 0.01 },
            101 + agent as u64,
            20_000,
            Some(agent * d..(agent + 1) * d),
        );
        assert!(
            !t.rejects(),
            "every step with reward profiles, agent {agent}: biased on the paper scenario: {t:?}"
        );
    }
}

/// Policies over features (beyond the paper's tables): the same tests on tiny-line with its
/// `distance` map (F = 3 < |S| = 4) and on the masked variant (a dense feature matrix per
/// agent, one agent without one action): eq. (18) alone and with the linear value baseline,
/// the every-step sum alone and with it, unbiased for kappa_p = 0, 1, 2; the linear baseline
/// cuts the spread of eq. (18).
#[test]
fn feature_policies_are_unbiased_for_kappa_p_0_1_2() {
    let linear = QBaseline::LinearValues { rate: 0.01 };
    for scenario in ["tiny-line+distance", "tiny-line+masked"] {
        for kappa_p in 0..=2 {
            let seed = 111 + kappa_p as u64;
            let plain = check_with(
                scenario,
                kappa_p,
                EstimatorLaw::paper,
                &mut |_, _, _, _, _| Subtract::Same(0.0),
                seed,
                SAMPLES / 2,
                None,
            );
            assert!(
                !plain.rejects(),
                "{scenario}, kappa_p = {kappa_p}: eq. (18) rejected: {plain:?}"
            );
            let mut b = learnt(scenario, kappa_p, linear);
            let with_b = check_with(
                scenario,
                kappa_p,
                EstimatorLaw::paper,
                &mut |i, q, snap, scope, rewards| b[i].take(q, snap, scope, rewards),
                seed,
                SAMPLES / 2,
                None,
            );
            assert!(
                !with_b.rejects(),
                "{scenario}, kappa_p = {kappa_p}: the linear baseline made eq. (18) biased: {with_b:?}"
            );
            assert!(
                with_b.total_variance < 0.5 * plain.total_variance,
                "{scenario}, kappa_p = {kappa_p}: the linear baseline did not halve the variance \
                 ({} against {})",
                with_b.total_variance,
                plain.total_variance
            );
            for kind in [QBaseline::None, linear] {
                let t = check_every_step(
                    scenario,
                    kappa_p,
                    EstimatorLaw::paper,
                    kind,
                    seed,
                    EVERY_STEP_SAMPLES,
                    None,
                );
                assert!(
                    !t.rejects(),
                    "{scenario}, kappa_p = {kappa_p}: every step with {kind:?} rejected: {t:?}"
                );
            }
        }
    }
}

/// Action-dependent features (theta_j shared by the actions, masked): eq. (18) and the
/// every-step sum with the linear baseline, unbiased at kappa_p = 1.
#[test]
fn action_feature_policies_are_unbiased() {
    let scenario = "tiny-line+actions";
    assert_eq!(spec_of(scenario).build().unwrap().dim(), 2);
    let plain = check_with(
        scenario,
        1,
        EstimatorLaw::paper,
        &mut |_, _, _, _, _| Subtract::Same(0.0),
        131,
        SAMPLES / 2,
        None,
    );
    assert!(!plain.rejects(), "eq. (18) rejected: {plain:?}");
    let linear = QBaseline::LinearValues { rate: 0.01 };
    let t = check_every_step(
        scenario,
        1,
        EstimatorLaw::paper,
        linear,
        132,
        EVERY_STEP_SAMPLES,
        None,
    );
    assert!(
        !t.rejects(),
        "every step with the linear baseline rejected: {t:?}"
    );
}

/// With features the test keeps its power: T1 drawn from 1 is rejected.
#[test]
fn feature_test_rejects_a_wrong_estimator() {
    let t = check_with(
        "tiny-line+distance",
        1,
        |g| EstimatorLaw {
            q_discount: g.sqrt(),
            t1_offset: 1,
        },
        &mut |_, _, _, _, _| Subtract::Same(0.0),
        121,
        SAMPLES,
        None,
    );
    assert!(
        t.rejects(),
        "T1 on {{1, 2, ...}} over features was not detected: {t:?}"
    );
}
