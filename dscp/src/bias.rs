//! `dscp bias`: the bias-variance table of the critic's lambda-returns (issue 33). At a fixed
//! theta that every agent knows exactly, for each lambda: fresh critics and baselines learn
//! from `--warm-up` episodes, then the critics are frozen (so the estimator has one mean) and
//! `--samples` episodes are drawn; the mean of the every-step estimates is compared with the
//! exact grad J of the factored structure (`learn::exact`). The baselines are frozen too, so
//! the measured episodes are independent. lambda = 1 is the unbiased
//! estimator: its error is noise alone, which the column "noise" predicts.

use clap::Args;
use common::learn::critic::{Critic, CriticSpec};
use common::learn::estimator::{EstimatorLaw, Sampler};
use common::learn::q_baseline::{Baseline, QBaseline};
use common::model::params::Params;
use common::model::rng::{stream, Who};
use common::protocol::scenario::Setup;
use std::path::PathBuf;

#[derive(Args)]
pub struct BiasArgs {
    /// Scenario file (JSON).
    #[arg(default_value = "scenarios/paper-path-planning.json")]
    scenario: PathBuf,
    /// Episodes measured per lambda (each one rollout of all agents).
    #[arg(long, default_value_t = 20_000)]
    samples: u64,
    /// Episodes the critics and baselines learn from before both are frozen and counted.
    #[arg(long, default_value_t = 20_000)]
    warm_up: u64,
    /// `zero`, `random:SEED` (uniform in [-1.5, 1.5]) or a final_theta.json of a run.
    #[arg(long, default_value = "zero")]
    theta: String,
    /// The lambdas to compare (1 = the unbiased Monte Carlo Q-hat).
    #[arg(long, value_delimiter = ',', default_value = "0,0.5,0.9,1")]
    lambdas: Vec<f64>,
    /// The critic's rate (`critic.rate`).
    #[arg(long, default_value_t = 0.01)]
    rate: f64,
    /// The state baseline subtracted from Q-hat^lambda (`none`, `state_values:RATE`, ...).
    #[arg(long, default_value = "state_values:0.01")]
    baseline: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Also DPG's and SAC's own gradients, in their class (independent policies, kappa_p =
    /// 0), against that class's exact grad J at the same theta.
    #[arg(long)]
    actor_critics: bool,
}

/// Batches of the measured episodes, for the standard errors (jackknife over batches).
const BATCHES: usize = 20;

/// One estimator's row.
pub struct BiasRow {
    /// `lambda L`, `DPG` or `SAC`.
    pub estimator: String,
    /// cos(mean estimate, grad J) and its standard error.
    pub cosine: (f64, f64),
    /// ||mean - grad J|| / ||grad J|| and its standard error.
    pub relative_error: (f64, f64),
    /// What noise alone gives: sqrt(trace Cov / samples) / ||grad J||.
    pub noise: f64,
    /// Sum over the N d coordinates of the variance of one episode's estimate, over N.
    pub variance_per_agent: f64,
}

/// `warm_up` calls of `draw(true)` (learning), then `samples` of `draw(false)` (frozen),
/// whose mean is compared with `grad` (N agents).
fn measure(
    estimator: String,
    grad: &[f64],
    n: usize,
    samples: u64,
    warm_up: u64,
    mut draw: impl FnMut(bool) -> Vec<f64>,
) -> BiasRow {
    for _ in 0..warm_up {
        draw(true);
    }
    let len = grad.len();
    let per_batch = (samples / BATCHES as u64).max(1);
    let samples = per_batch * BATCHES as u64;
    let mut batch_sums = vec![vec![0.0; len]; BATCHES];
    let (mut mean, mut m2) = (vec![0.0; len], vec![0.0; len]);
    for m in 0..samples {
        let g = draw(false);
        for (s, x) in batch_sums[(m / per_batch) as usize].iter_mut().zip(&g) {
            *s += x;
        }
        let count = (m + 1) as f64;
        for ((x, mu), s) in g.iter().zip(&mut mean).zip(&mut m2) {
            let delta = x - *mu;
            *mu += delta / count;
            *s += delta * (x - *mu);
        }
    }
    let norm_g = norm(grad);
    let stats = |m: &[f64]| {
        let err: Vec<f64> = m.iter().zip(grad).map(|(a, b)| a - b).collect();
        (dot(m, grad) / (norm(m) * norm_g), norm(&err) / norm_g)
    };
    let (cosine, rel) = stats(&mean);
    // Leave one batch out.
    let total: Vec<f64> = mean.iter().map(|m| m * samples as f64).collect();
    let loo: Vec<(f64, f64)> = batch_sums
        .iter()
        .map(|b| {
            let m: Vec<f64> = total
                .iter()
                .zip(b)
                .map(|(t, x)| (t - x) / (samples - per_batch) as f64)
                .collect();
            stats(&m)
        })
        .collect();
    let jack = |f: fn(&(f64, f64)) -> f64| {
        let v: Vec<f64> = loo.iter().map(f).collect();
        let mu = v.iter().sum::<f64>() / v.len() as f64;
        let b = BATCHES as f64;
        ((b - 1.0) / b * v.iter().map(|x| (x - mu) * (x - mu)).sum::<f64>()).sqrt()
    };
    let trace: f64 = m2.iter().sum::<f64>() / (samples - 1) as f64;
    BiasRow {
        estimator,
        cosine: (cosine, jack(|s| s.0)),
        relative_error: (rel, jack(|s| s.1)),
        noise: (trace / samples as f64).sqrt() / norm_g,
        variance_per_agent: trace / n as f64,
    }
}

/// One lambda: warm-up with learning, then `samples` episodes with the critics and the
/// baselines frozen.
#[allow(clippy::too_many_arguments)]
pub fn bias_row(
    setup: &Setup,
    theta: &Params,
    grad: &Params,
    spec: CriticSpec,
    baseline: QBaseline,
    samples: u64,
    warm_up: u64,
    seed: u64,
) -> BiasRow {
    let n = setup.n();
    let features = setup.policy.features().clone();
    let na = setup.policy.n_actions();
    let mut critics: Vec<Critic> = (0..n)
        .map(|l| Critic::new(spec, l, features.clone(), na))
        .collect();
    let mut baselines: Vec<Baseline> = (0..n)
        .map(|i| Baseline::new(baseline, setup.baseline_shape(i)))
        .collect();
    let law = EstimatorLaw::paper(setup.gamma());
    let sampler = Sampler::of(setup.problem());
    let mut rng = stream(seed, Who::Env, 1);
    let label = format!("lambda {}", spec.lambda);
    measure(label, grad.as_slice(), n, samples, warm_up, |learn| {
        sampler.critic_gradients(
            theta,
            law,
            &mut |i, q, snapshots, scope, terms, h| match learn {
                true => baselines[i].take_every_step_terms(q, snapshots, scope, terms, h.t2),
                // Frozen with the critics: the measured episodes are then independent, and
                // "noise alone" is what an unbiased estimator's error would be.
                false => snapshots
                    .iter()
                    .map(|s| baselines[i].value(s, h.t2 as usize + 1))
                    .collect(),
            },
            &mut critics,
            learn,
            &mut rng,
        )
    })
}

/// DPG's or SAC's own gradient (`LocalActorCritic::episode_gradient`) at theta in their
/// class (independent policies, kappa_p = 0), against that class's exact grad J; the critic
/// at the rate of the recorded sweep (docs/REPRODUCTION.md), learning during the warm-up.
fn actor_critic_row(
    spec: &common::protocol::scenario::ScenarioSpec,
    theta: &Params,
    sac: bool,
    samples: u64,
    warm_up: u64,
    seed: u64,
) -> Result<BiasRow, String> {
    use common::run::baselines::{dpg, BaselineConfig};
    let mut spec = spec.clone();
    spec.kappa_p = 0;
    spec.seed = seed;
    let setup = std::sync::Arc::new(spec.build().map_err(|e| e.to_string())?);
    let ev = common::learn::exact::Exact::new(setup.problem()).evaluate(theta, true);
    let grad = ev.gradient.expect("asked for");
    let mut cfg = BaselineConfig::default_for(&setup);
    cfg.critic_rate = if sac { 1.0 } else { 0.1 };
    let mut m = match sac {
        true => common::run::baselines::sac(setup.clone(), cfg),
        false => dpg(setup.clone(), cfg),
    };
    m.set_theta(theta.clone());
    let label = format!(
        "{} (kappa_p = 0, critic rate {})",
        if sac { "SAC" } else { "DPG" },
        cfg.critic_rate
    );
    Ok(measure(
        label,
        grad.as_slice(),
        setup.n(),
        samples,
        warm_up,
        |learn| m.episode_gradient(learn),
    ))
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

pub fn bias(a: &BiasArgs) -> Result<(), String> {
    let spec = common::run::cli::load_spec(&a.scenario, &Default::default())?;
    let setup = spec
        .build()
        .map_err(|e| format!("scenario {}: {e}", a.scenario.display()))?;
    if setup.policy.features().is_observed() {
        return Err(format!(
            "scenario {}: its model answers feature vectors, so there is no exact grad J to compare with",
            a.scenario.display()
        ));
    }
    if a.samples < BATCHES as u64 * 2 {
        return Err(format!("--samples: must be at least {}", 2 * BATCHES));
    }
    let baseline = common::run::cli::parse_q_baseline(&a.baseline)?;
    let specs = a
        .lambdas
        .iter()
        .map(|&lambda| {
            let s = CriticSpec {
                lambda,
                rate: a.rate,
            };
            match s.invalid() {
                Some((field, why)) => Err(format!("--lambdas/--rate: {field} {why}")),
                None => Ok(s),
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    let theta = crate::variance::theta_from(&a.theta, &setup)?;
    let ev = common::learn::exact::Exact::new(setup.problem()).evaluate(&theta, true);
    let grad = ev.gradient.expect("asked for");
    println!(
        "{}: theta = {}, J = {:.6}, ||grad J|| = {:.4e}, kappa_p = {}; per lambda {} episodes after {} warm-up episodes (critic rate {}, baseline {}, seed {})",
        setup.spec.name,
        a.theta,
        ev.objective,
        norm(grad.as_slice()),
        setup.spec.kappa_p,
        a.samples,
        a.warm_up,
        a.rate,
        a.baseline,
        a.seed
    );
    println!("| estimator | cos(mean, grad J) | ||mean - grad J|| / ||grad J|| | noise alone | variance per agent |");
    println!("|---|---|---|---|---|");
    let mut rows: Vec<BiasRow> = specs
        .into_iter()
        .map(|s| {
            bias_row(
                &setup, &theta, &grad, s, baseline, a.samples, a.warm_up, a.seed,
            )
        })
        .collect();
    if a.actor_critics {
        for sac in [false, true] {
            rows.push(actor_critic_row(
                &spec, &theta, sac, a.samples, a.warm_up, a.seed,
            )?);
        }
    }
    for r in rows {
        println!(
            "| {} | {:.4} +- {:.4} | {:.4} +- {:.4} | {:.4} | {:.4} |",
            r.estimator,
            r.cosine.0,
            r.cosine.1,
            r.relative_error.0,
            r.relative_error.1,
            r.noise,
            r.variance_per_agent
        );
    }
    Ok(())
}
