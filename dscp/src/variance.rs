//! `dscp variance`: the spread of one sample of eq. (18) at a fixed theta, per estimator (the
//! paper's, each baseline of `q_baseline`, and the every-step estimator with each), so that
//! variance reduction is measured, not assumed. Every agent knows theta exactly (theta-hat^i = theta), so what is measured is the
//! estimator's own noise. The baselines learn online from the samples, as in a run, after a
//! warm-up whose samples are not counted.

use clap::Args;
use common::learn::estimator::{EstimatorLaw, Sampler};
use common::learn::q_baseline::{Baseline, QBaseline};
use common::model::params::Params;
use common::model::rng::{stream, Who};
use common::protocol::scenario::Setup;
use std::path::PathBuf;

#[derive(Args)]
pub struct VarianceArgs {
    /// Scenario file (JSON).
    #[arg(default_value = "scenarios/paper-path-planning.json")]
    scenario: PathBuf,
    /// Samples of eq. (18) per estimator (each one rollout of all agents).
    #[arg(long, default_value_t = 100_000)]
    samples: u64,
    /// Samples each baseline learns from before counting starts.
    #[arg(long, default_value_t = 10_000)]
    warm_up: u64,
    /// `zero`, `random:SEED` (uniform in [-1.5, 1.5]) or a final_theta.json of a run.
    #[arg(long, default_value = "zero")]
    theta: String,
    /// Estimators to compare: a baseline (`none`, `running_mean:RATE`, `state_values:RATE`,
    /// `action_values:RATE`, `reward_profiles:RATE`) for eq. (18), or `every_step+BASELINE`
    /// for the every-step estimator with it. The first is the reference of "reduction".
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "none,running_mean:0.01,state_values:0.01,action_values:0.01,reward_profiles:0.01,every_step+none,every_step+reward_profiles:0.01"
    )]
    estimators: Vec<String>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

/// One estimator of `dscp variance`: eq. (18) or every step, with a baseline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimator {
    pub every_step: bool,
    pub baseline: QBaseline,
}

impl Estimator {
    pub fn parse(s: &str) -> Result<Estimator, String> {
        let (every_step, b) = match s.strip_prefix("every_step+") {
            Some(b) => (true, b),
            None => (false, s),
        };
        Ok(Estimator {
            every_step,
            baseline: common::run::cli::parse_q_baseline(b)?,
        })
    }
}

/// The measured spread of one estimator.
pub struct Spread {
    pub estimator: Estimator,
    /// sum over the N d coordinates of the sample variance, divided by N.
    pub variance_per_agent: f64,
    /// ||mean of the samples - grad J||^2 / N: near variance_per_agent / samples when unbiased.
    pub bias2_per_agent: f64,
}

/// One estimator's spread: `samples` draws after `warm_up`, from the env stream of `seed`.
pub fn spread(
    setup: &Setup,
    theta: &Params,
    grad: &Params,
    estimator: Estimator,
    samples: u64,
    warm_up: u64,
    seed: u64,
) -> Spread {
    let (n, d) = (setup.n(), setup.dim());
    let mut baselines: Vec<Baseline> = (0..n)
        .map(|i| Baseline::new(estimator.baseline, setup.baseline_shape(i)))
        .collect();
    let law = EstimatorLaw::paper(setup.gamma());
    let sampler = Sampler::of(setup.problem());
    let mut rng = stream(seed, Who::Env, 1);
    let (mut mean, mut m2) = (vec![0.0; n * d], vec![0.0; n * d]);
    for k in 0..warm_up + samples {
        let g = if estimator.every_step {
            sampler.every_step_gradients(
                theta,
                law,
                &mut |i, q, snapshots, scope, rewards, h| {
                    baselines[i].take_every_step(q, snapshots, scope, rewards, h.t2)
                },
                &mut rng,
            )
        } else {
            sampler.gradients(
                theta,
                law,
                &mut |i, q, snapshot, scope, rewards| {
                    baselines[i].take(q, snapshot, scope, rewards)
                },
                &mut rng,
            )
        };
        if k < warm_up {
            continue;
        }
        // Welford, per coordinate.
        let m = (k - warm_up + 1) as f64;
        for ((x, mu), s) in g.iter().zip(&mut mean).zip(&mut m2) {
            let delta = x - *mu;
            *mu += delta / m;
            *s += delta * (x - *mu);
        }
    }
    let variance: f64 = m2.iter().sum::<f64>() / (samples.max(2) - 1) as f64;
    let bias2: f64 = mean
        .iter()
        .zip(grad.as_slice())
        .map(|(m, g)| (m - g) * (m - g))
        .sum();
    Spread {
        estimator,
        variance_per_agent: variance / n as f64,
        bias2_per_agent: bias2 / n as f64,
    }
}

pub fn theta_from(arg: &str, setup: &Setup) -> Result<Params, String> {
    let (n, d) = (setup.n(), setup.dim());
    if arg == "zero" {
        return Ok(Params::zeros(n, d));
    }
    if let Some(seed) = arg.strip_prefix("random:") {
        let seed: u64 = seed
            .parse()
            .map_err(|e| format!("--theta `{arg}`: seed: {e}"))?;
        // The stream of tests/unbiasedness.rs, so both measure at the same theta.
        return Ok(Params::uniform(
            n,
            d,
            1.5,
            &mut stream(seed, Who::Graph, 99),
        ));
    }
    crate::read_theta(std::path::Path::new(arg), setup)
}

pub fn variance(a: &VarianceArgs) -> Result<(), String> {
    let spec = common::run::cli::load_spec(&a.scenario, &Default::default())?;
    let setup = spec
        .build()
        .map_err(|e| format!("scenario {}: {e}", a.scenario.display()))?;
    let estimators = a
        .estimators
        .iter()
        .map(|s| Estimator::parse(s))
        .collect::<Result<Vec<_>, _>>()?;
    if a.samples < 2 {
        return Err("--samples: must be at least 2".into());
    }
    let theta = theta_from(&a.theta, &setup)?;
    let ev = common::learn::exact::Exact::new(setup.problem()).evaluate(&theta, true);
    let grad = ev.gradient.expect("asked for");
    let g2 = grad.as_slice().iter().map(|g| g * g).sum::<f64>() / setup.n() as f64;
    println!(
        "{}: theta = {}, J = {:.6}, ||grad J||^2 / N = {:.4e}; {} samples per estimator after {} warm-up samples (seed {})",
        setup.spec.name, a.theta, ev.objective, g2, a.samples, a.warm_up, a.seed
    );
    println!("| estimator | variance per agent | reduction | ||mean - grad J||^2 / N | variance / samples |");
    println!("|---|---|---|---|---|");
    let mut first = None;
    for e in estimators {
        let s = spread(&setup, &theta, &grad, e, a.samples, a.warm_up, a.seed);
        let base = *first.get_or_insert(s.variance_per_agent);
        println!(
            "| {} | {:.4} | {:.2}x | {:.3e} | {:.3e} |",
            label(s.estimator),
            s.variance_per_agent,
            base / s.variance_per_agent,
            s.bias2_per_agent,
            s.variance_per_agent / a.samples as f64
        );
    }
    Ok(())
}

pub fn label(e: Estimator) -> String {
    let b = baseline_label(e.baseline);
    match e.every_step {
        false => format!("eq. (18) + {b}"),
        true => format!("every step + {b}"),
    }
}

fn baseline_label(e: QBaseline) -> String {
    match e {
        QBaseline::None => "none".into(),
        QBaseline::RunningMean { rate } => format!("running_mean:{rate}"),
        QBaseline::StateValues { rate } => format!("state_values:{rate}"),
        QBaseline::ActionValues { rate } => format!("action_values:{rate}"),
        QBaseline::RewardProfiles { rate } => format!("reward_profiles:{rate}"),
        QBaseline::LinearValues { rate } => format!("linear_values:{rate}"),
    }
}
