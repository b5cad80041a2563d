//! Scenario values that every command can override from the command line (feature `cli`).
//! Overrides are validated like the file; every process of one run must be given the same,
//! which the scenario hash checks.

use crate::learn::critic::CriticSpec;
use crate::learn::estimator::GradientEstimator;
use crate::learn::optimizer::Optimizer;
use crate::learn::q_baseline::QBaseline;
use crate::learn::schedule::StepSize;
use crate::protocol::estimates::EstimatesSpec;
use crate::protocol::scenario::ScenarioSpec;
use clap::Args;
use std::path::Path;

#[derive(Args, Clone, Debug, Default)]
pub struct Overrides {
    /// Number of iterations T.
    #[arg(long)]
    pub iterations: Option<u64>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub kappa_p: Option<u32>,
    #[arg(long)]
    pub kappa_r: Option<u32>,
    /// `constant:VALUE` or `harmonic:A:B` (eta_t = A / (B + t)).
    #[arg(long)]
    pub step_size: Option<String>,
    /// `push_sum` (the paper), `local_push_sum` (R = 2 kappa_p) or `local_push_sum:R`
    /// (docs/LOCAL_PUSH_SUM.md).
    #[arg(long)]
    pub estimates: Option<String>,
    /// Variance reduction of eq. (18) (beyond the paper): `none`, `running_mean:RATE`,
    /// `state_values:RATE`, `action_values:RATE`, `reward_profiles:RATE` or
    /// `linear_values:RATE` (common/src/learn/q_baseline.rs).
    #[arg(long)]
    pub q_baseline: Option<String>,
    /// How the gradient uses the episode: `paper` (eq. 18, one sample at T1) or `every_step`
    /// (beyond the paper; docs/VARIANCE_REDUCTION.md).
    #[arg(long)]
    pub gradient_estimator: Option<String>,
    /// The local update of theta_i: `sgd` (eq. 19), `adam` (beta1 0.9, beta2 0.999, epsilon
    /// 1e-8), `adam:B1:B2:EPS`, `rms_prop:BETA:EPS` (beyond the paper; common/src/learn/optimizer.rs).
    #[arg(long)]
    pub optimizer: Option<String>,
    /// The feature map of the policies: `one_hot` (the paper's tables) or a map the
    /// environment names (path planning: `distance`; power control: `linear`); matrices
    /// are given in the scenario file (`"features": {"matrix": ...}`).
    #[arg(long)]
    pub features: Option<String>,
    /// A learned critic and lambda-returns (beyond the paper; with `every_step`):
    /// `LAMBDA:RATE`, or `none` (common/src/learn/critic.rs).
    #[arg(long)]
    pub critic: Option<String>,
}

impl Overrides {
    pub fn apply(&self, spec: &mut ScenarioSpec) -> Result<(), String> {
        if let Some(v) = self.iterations {
            spec.iterations = v;
        }
        if let Some(v) = self.seed {
            spec.seed = v;
        }
        if let Some(v) = self.kappa_p {
            spec.kappa_p = v;
        }
        if let Some(v) = self.kappa_r {
            spec.kappa_r = v;
        }
        if let Some(s) = &self.step_size {
            spec.step_size = parse_step_size(s)?;
        }
        if let Some(s) = &self.estimates {
            spec.estimates = parse_estimates(s)?;
        }
        if let Some(s) = &self.q_baseline {
            spec.q_baseline = parse_q_baseline(s)?;
        }
        if let Some(s) = &self.gradient_estimator {
            spec.gradient_estimator = parse_gradient_estimator(s)?;
        }
        if let Some(s) = &self.optimizer {
            spec.optimizer = parse_optimizer(s)?;
        }
        if let Some(s) = &self.features {
            spec.features = crate::model::features::FeatureSpec::named(s);
        }
        if let Some(s) = &self.critic {
            spec.critic = parse_critic(s)?;
        }
        Ok(())
    }
}

pub fn parse_step_size(s: &str) -> Result<StepSize, String> {
    let parts: Vec<&str> = s.split(':').collect();
    let num = |x: &str| {
        x.parse::<f64>()
            .map_err(|e| format!("--step-size `{s}`: `{x}`: {e}"))
    };
    match parts.as_slice() {
        ["constant", v] => Ok(StepSize::Constant { value: num(v)? }),
        ["harmonic", a, b] => Ok(StepSize::Harmonic {
            a: num(a)?,
            b: num(b)?,
        }),
        _ => Err(format!(
            "--step-size `{s}`: expected constant:VALUE or harmonic:A:B"
        )),
    }
}

pub fn parse_estimates(s: &str) -> Result<EstimatesSpec, String> {
    match s.split(':').collect::<Vec<_>>().as_slice() {
        ["push_sum"] => Ok(EstimatesSpec::PushSum),
        ["local_push_sum"] => Ok(EstimatesSpec::LocalPushSum { radius: None }),
        ["local_push_sum", r] => Ok(EstimatesSpec::LocalPushSum {
            radius: Some(
                r.parse()
                    .map_err(|e| format!("--estimates `{s}`: radius `{r}`: {e}"))?,
            ),
        }),
        _ => Err(format!(
            "--estimates `{s}`: expected push_sum, local_push_sum or local_push_sum:R"
        )),
    }
}

pub fn parse_q_baseline(s: &str) -> Result<QBaseline, String> {
    let rate = |x: &str| {
        x.parse::<f64>()
            .map_err(|e| format!("--q-baseline `{s}`: rate `{x}`: {e}"))
    };
    match s.split(':').collect::<Vec<_>>().as_slice() {
        ["none"] => Ok(QBaseline::None),
        ["running_mean", r] => Ok(QBaseline::RunningMean { rate: rate(r)? }),
        ["state_values", r] => Ok(QBaseline::StateValues { rate: rate(r)? }),
        ["action_values", r] => Ok(QBaseline::ActionValues { rate: rate(r)? }),
        ["reward_profiles", r] => Ok(QBaseline::RewardProfiles { rate: rate(r)? }),
        ["linear_values", r] => Ok(QBaseline::LinearValues { rate: rate(r)? }),
        _ => Err(format!(
            "--q-baseline `{s}`: expected none, running_mean:RATE, state_values:RATE, action_values:RATE, reward_profiles:RATE or linear_values:RATE"
        )),
    }
}

pub fn parse_critic(s: &str) -> Result<Option<CriticSpec>, String> {
    let num = |x: &str| {
        x.parse::<f64>()
            .map_err(|e| format!("--critic `{s}`: `{x}`: {e}"))
    };
    match s.split(':').collect::<Vec<_>>().as_slice() {
        ["none"] => Ok(None),
        [lambda, rate] => Ok(Some(CriticSpec {
            lambda: num(lambda)?,
            rate: num(rate)?,
        })),
        _ => Err(format!("--critic `{s}`: expected LAMBDA:RATE or none")),
    }
}

pub fn parse_gradient_estimator(s: &str) -> Result<GradientEstimator, String> {
    match s {
        "paper" => Ok(GradientEstimator::Paper),
        "every_step" => Ok(GradientEstimator::EveryStep),
        _ => Err(format!(
            "--gradient-estimator `{s}`: expected paper or every_step"
        )),
    }
}

pub fn parse_optimizer(s: &str) -> Result<Optimizer, String> {
    let num = |x: &str| {
        x.parse::<f64>()
            .map_err(|e| format!("--optimizer `{s}`: `{x}`: {e}"))
    };
    match s.split(':').collect::<Vec<_>>().as_slice() {
        ["sgd"] => Ok(Optimizer::Sgd),
        ["adam"] => Ok(Optimizer::adam()),
        ["adam", b1, b2, eps] => Ok(Optimizer::Adam {
            beta1: num(b1)?,
            beta2: num(b2)?,
            epsilon: num(eps)?,
        }),
        ["rms_prop", beta, eps] => Ok(Optimizer::RmsProp {
            beta: num(beta)?,
            epsilon: num(eps)?,
        }),
        _ => Err(format!(
            "--optimizer `{s}`: expected sgd, adam, adam:B1:B2:EPS or rms_prop:BETA:EPS"
        )),
    }
}

/// Reads a scenario file and applies the overrides (not yet validated: call `build`).
pub fn load_spec(path: &Path, overrides: &Overrides) -> Result<ScenarioSpec, String> {
    let mut spec = ScenarioSpec::from_file(path).map_err(|e| e.to_string())?;
    overrides.apply(&mut spec)?;
    Ok(spec)
}
