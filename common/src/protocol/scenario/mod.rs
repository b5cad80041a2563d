//! Scenario files (JSON): topology, environment and its parameters, gamma, kappa_p, kappa_r,
//! policy self-weight, step-size schedule, iterations, seed. Unknown fields and invalid values
//! are errors that name the field.
//!
//! This file holds the spec (what the file says, parsed) and its errors; `build.rs` checks
//! every value and builds the environment, graph and policy; `setup.rs` is the built `Setup`
//! that the cores and runners read.

mod build;
mod setup;

pub use setup::Setup;

use crate::learn::estimator::GradientEstimator;
use crate::learn::optimizer::Optimizer;
use crate::learn::q_baseline::QBaseline;
use crate::learn::schedule::StepSize;
use crate::model::env::tabular::TabularSpec;
use crate::model::env::FactoredEnv;
use crate::model::features::FeatureSpec;
use crate::model::graph::Graph;
use crate::protocol::estimates::EstimatesSpec;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub graph: GraphSpec,
    pub environment: EnvSpec,
    /// Discount factor gamma in (0, 1).
    pub gamma: f64,
    /// Policy coupling radius kappa_p >= 0.
    pub kappa_p: u32,
    /// Reward coupling radius kappa_r >= 1 (Assumption 6).
    pub kappa_r: u32,
    /// w_self in (0, 1]: weight of the agent's own parameters in its logits.
    pub policy_self_weight: f64,
    /// The feature map phi(s) the policies read the states through (beyond the paper):
    /// absent or `"one_hot"` = the paper's tables (`model::features`).
    #[serde(default, skip_serializing_if = "FeatureSpec::is_one_hot")]
    pub features: FeatureSpec,
    /// phi_j(s) as |A| blocks of F / |A| features, one per action, with theta_j in R^{F/|A|}
    /// shared by the actions: z_j(s, a) = phi_j(s, a)^T theta (beyond the paper;
    /// `model::policy`); absent or false = one column of theta per action.
    #[serde(default, skip_serializing_if = "is_false")]
    pub action_features: bool,
    pub step_size: StepSize,
    /// How agents estimate the others' parameters: the paper's push-sum (absent, or
    /// `{"kind": "push_sum"}`) or the localized one (`{"kind": "local_push_sum", "radius": R}`).
    #[serde(default, skip_serializing_if = "is_paper_estimates")]
    pub estimates: EstimatesSpec,
    /// Variance reduction of eq. (18) (beyond the paper); absent = the paper's estimator.
    #[serde(default, skip_serializing_if = "is_no_baseline")]
    pub q_baseline: QBaseline,
    /// How the gradient uses the episode (beyond the paper): absent = eq. (18)'s one sample at
    /// T1, `"every_step"` = every tau <= T1 (docs/VARIANCE_REDUCTION.md).
    #[serde(default, skip_serializing_if = "is_paper_gradient")]
    pub gradient_estimator: GradientEstimator,
    /// A learned critic and lambda-returns in place of eq. (16)'s Q-hat (beyond the paper;
    /// needs `"gradient_estimator": "every_step"`): `{"lambda": L, "rate": R}`
    /// (common/src/learn/critic.rs); absent = the unbiased Monte Carlo Q-hat.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic: Option<crate::learn::critic::CriticSpec>,
    /// The local update of theta_i (beyond the paper): absent = eq. (19), or
    /// `{"kind": "adam", ...}` / `{"kind": "rms_prop", ...}` (common/src/learn/optimizer.rs).
    #[serde(default, skip_serializing_if = "is_sgd")]
    pub optimizer: Optimizer,
    /// theta_{i,1} (beyond the paper, which starts from 0): one row of d = F |A| numbers
    /// per agent of the graph; absent = 0. Every agent reads every row, so the push-sum
    /// estimates start exact (`ParamEstimates::start_from`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_theta: Option<Vec<Vec<f64>>>,
    /// Number of policy iterations T.
    pub iterations: u64,
    pub seed: u64,
    /// Scripted membership changes (agents that leave, join, edges added and removed), each
    /// at an iteration boundary (`membership`); absent = the graph is fixed for the run.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub membership: Vec<crate::protocol::membership::Change>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum GraphSpec {
    Edges {
        n: usize,
        edges: Vec<(usize, usize)>,
    },
    Ring {
        n: usize,
    },
    Line {
        n: usize,
    },
    Grid {
        rows: usize,
        cols: usize,
    },
    Prism {
        k: usize,
    },
    RandomGeometric {
        n: usize,
        radius: f64,
        seed: u64,
        /// Join each component to the nearest point outside it until connected (for sparse
        /// graphs below the connectivity threshold); absent = false (disconnected is an error).
        #[serde(default, skip_serializing_if = "is_false")]
        bridge: bool,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum EnvSpec {
    PathPlanning(PathPlanningSpec),
    PowerControl(PowerControlSpec),
    /// Any tabular factored MDP with pairwise rewards (`env::tabular`).
    Tabular(TabularSpec),
    /// An environment defined in the user's own crate: built by the `EnvFactory` its programs
    /// pass to `build_with` (docs/PROBLEMS.md, examples/traffic).
    Custom(CustomEnvSpec),
    /// A transition model served by another process over Zenoh (`served`; only the
    /// env-server and the agents run it).
    Served(crate::model::env::served::ServedEnvSpec),
}

/// `{"kind": "custom", "name": ..., "params": {...}}`: the name and parameters the user's
/// factory reads (part of the scenario hash like every other field).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CustomEnvSpec {
    pub name: String,
    #[serde(default)]
    pub params: serde_json::Value,
}

/// Builds the environments of `"kind": "custom"` scenarios: the one hook a program that
/// brings its own `FactoredEnv` passes in (`ScenarioSpec::build_with`, the agent and
/// env-server libraries). Errors are reported under `environment`.
pub type EnvFactory =
    fn(spec: &CustomEnvSpec, graph: &Graph, kappa_r: u32) -> Result<Box<dyn FactoredEnv>, String>;

/// The factory of the stock programs: they know no custom environment.
pub fn no_custom_env(
    spec: &CustomEnvSpec,
    _graph: &Graph,
    _kappa_r: u32,
) -> Result<Box<dyn FactoredEnv>, String> {
    Err(format!(
        "kind `custom` (name `{}`) needs a program built with that environment (see docs/PROBLEMS.md, \
         \"Bring your own problem\"); this one knows path_planning, power_control and tabular",
        spec.name
    ))
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LocationSpec {
    pub name: String,
    /// Names of the out-edge targets; the first is action 1, the second action 2.
    pub out: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathPlanningSpec {
    pub locations: Vec<LocationSpec>,
    pub destination: String,
    /// Agent k starts at starts[k mod starts.len()].
    pub starts: Vec<String>,
    pub r_eps: f64,
    pub w_c: f64,
    /// The destination is absorbing and free (scenarios.md section 1); false = the literal
    /// formula, which charges -r_eps at the destination too.
    #[serde(default = "yes")]
    pub arrival_is_free: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn is_paper_estimates(e: &EstimatesSpec) -> bool {
    *e == EstimatesSpec::PushSum
}

fn is_paper_gradient(g: &GradientEstimator) -> bool {
    *g == GradientEstimator::Paper
}

fn is_sgd(o: &Optimizer) -> bool {
    *o == Optimizer::Sgd
}

fn is_no_baseline(b: &QBaseline) -> bool {
    *b == QBaseline::None
}

fn yes() -> bool {
    true
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PowerControlSpec {
    pub p_max: usize,
    pub direct_gain: f64,
    /// [low, high] of the uniform cross gains g_ij.
    pub cross_gain: (f64, f64),
    pub gain_seed: u64,
    pub sigma: f64,
    pub u: f64,
    pub initial_power: usize,
}

/// A scenario error: the file, the field and what is wrong.
#[derive(Clone, Debug, PartialEq)]
pub struct ScenarioError {
    pub file: Option<String>,
    pub field: String,
    pub message: String,
}

impl fmt::Display for ScenarioError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(file) = &self.file {
            write!(f, "scenario {file}: ")?;
        }
        if self.field.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "field `{}`: {}", self.field, self.message)
        }
    }
}

impl std::error::Error for ScenarioError {}

fn err(field: &str, message: impl Into<String>) -> ScenarioError {
    ScenarioError {
        file: None,
        field: field.to_string(),
        message: message.into(),
    }
}

impl ScenarioSpec {
    /// Parses JSON, naming the field of any error.
    pub fn from_json(text: &str) -> Result<ScenarioSpec, ScenarioError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let field = if path == "." { String::new() } else { path };
            ScenarioError {
                file: None,
                field,
                message: inner.to_string(),
            }
        })
    }

    pub fn from_file(path: &Path) -> Result<ScenarioSpec, ScenarioError> {
        let with_file = |mut e: ScenarioError| {
            e.file = Some(path.display().to_string());
            e
        };
        let text = std::fs::read_to_string(path)
            .map_err(|e| with_file(err("", format!("cannot read the file: {e}"))))?;
        ScenarioSpec::from_json(&text).map_err(with_file)
    }

    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).expect("a spec serialises")
    }
}

/// FNV-1a, 64 bit: a stable fingerprint (not a security hash).
pub fn fnv1a(text: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}
