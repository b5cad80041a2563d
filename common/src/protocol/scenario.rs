//! Scenario files (JSON): topology, environment and its parameters, gamma, kappa_p, kappa_r,
//! policy self-weight, step-size schedule, iterations, seed. Unknown fields and invalid values
//! are errors that name the field.

use crate::learn::estimator::GradientEstimator;
use crate::learn::optimizer::Optimizer;
use crate::learn::q_baseline::QBaseline;
use crate::learn::schedule::StepSize;
use crate::model::env::path_planning::{LocationMap, PathPlanning, PathPlanningParams};
use crate::model::env::power_control::{PowerControl, PowerControlParams};
use crate::model::env::tabular::{Tabular, TabularSpec};
use crate::model::env::FactoredEnv;
use crate::model::features::{FeatureMap, FeatureSpec};
use crate::model::graph::Graph;
use crate::model::policy::CoupledSoftmax;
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
    /// The local update of theta_i (beyond the paper): absent = eq. (19), or
    /// `{"kind": "adam", ...}` / `{"kind": "rms_prop", ...}` (common/src/learn/optimizer.rs).
    #[serde(default, skip_serializing_if = "is_sgd")]
    pub optimizer: Optimizer,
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
    /// pass to `build_with` (README "Bring your own problem", examples/traffic).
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
        "kind `custom` (name `{}`) needs a program built with that environment (see README, \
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

/// Everything a run needs, built and validated from a spec.
pub struct Setup {
    pub spec: ScenarioSpec,
    pub graph: Graph,
    pub env: Box<dyn FactoredEnv>,
    pub policy: CoupledSoftmax,
    /// A hash of the canonical spec: processes of one run must agree on it.
    pub hash: String,
    /// The members of this setup's epoch, sorted (all of 0..N without membership changes;
    /// `graph` then has the other ids of the universe as isolated vertices).
    pub members: Vec<usize>,
    /// The first iteration of this setup's epoch (1 for the scenario's own graph).
    pub first: u64,
    /// The theta of agents that join at `first` with one of their own (`Epoch::start_theta`).
    pub start_theta: std::collections::BTreeMap<usize, Vec<f64>>,
    /// The factory of custom environments the setup was built with (for the epochs after).
    custom: EnvFactory,
}

impl Setup {
    /// The number of ids (the universe 0..U under membership changes; N otherwise).
    pub fn n(&self) -> usize {
        self.graph.n()
    }
    /// The number of members of this epoch: the N of eq. (16) and of the exact J.
    pub fn n_members(&self) -> usize {
        self.members.len()
    }
    pub fn is_member(&self, i: usize) -> bool {
        self.members.binary_search(&i).is_ok()
    }
    /// This setup's epoch, unless it is the scenario's own graph with every id a member (a
    /// served model is told the epoch in every query when it is not).
    pub fn changed_epoch(&self) -> Option<crate::protocol::membership::Epoch> {
        (self.first > 1 || self.members.len() != self.n()).then(|| {
            crate::protocol::membership::Epoch {
                first: self.first,
                members: self.members.clone(),
                edges: self.graph.edges(),
                cause: String::new(),
                start_theta: self.start_theta.clone(),
            }
        })
    }
    /// The setup of a later epoch: the same spec (and hash), over the epoch's graph of
    /// `universe` ids. Custom environments are refused (their per-agent data may depend on
    /// the graph they were built on).
    pub fn for_epoch(
        &self,
        epoch: &crate::protocol::membership::Epoch,
        universe: usize,
    ) -> Result<Setup, ScenarioError> {
        let graph = epoch.graph(universe).map_err(|e| {
            err(
                "membership",
                format!("epoch at iteration {}: {e}", epoch.first),
            )
        })?;
        let scenario_n = build_graph(&self.spec.graph)?.n();
        let mut s = self.spec.build_on(graph, self.custom, scenario_n)?;
        s.members = epoch.members.clone();
        s.first = epoch.first;
        s.start_theta = epoch.start_theta.clone();
        Ok(s)
    }
    /// d = |S| |A|.
    pub fn dim(&self) -> usize {
        self.policy.dim()
    }
    pub fn gamma(&self) -> f64 {
        self.spec.gamma
    }
    /// What agent i's Q-hat baseline is shaped by (`q_baseline`).
    pub fn baseline_shape(&self, i: usize) -> crate::learn::q_baseline::Shape {
        crate::learn::q_baseline::Shape {
            policy_scope: self.graph.k_hop(i, self.spec.kappa_p).len(),
            n_states: self.policy.n_states(),
            n_actions: self.policy.n_actions(),
            gamma: self.gamma(),
            n_agents: self.n_members(),
            features: self.policy.features().clone(),
        }
    }
    /// The agents whose parameters agent i estimates, ascending: all N with the paper's
    /// push-sum, N^R_i with the localized one.
    pub fn estimated_ids(&self, i: usize) -> Vec<usize> {
        crate::protocol::estimates::estimated_ids(
            &self.graph,
            self.spec.estimates,
            self.spec.kappa_p,
            i,
        )
    }
    /// The relay radius kappa_p + kappa_r: rewards come from N^{kappa_p + kappa_r}_i.
    pub fn reward_radius(&self) -> u32 {
        self.spec.kappa_p + self.spec.kappa_r
    }
    /// This epoch's problem, as the estimators and the exact evaluator read it.
    pub fn problem(&self) -> crate::model::problem::Problem<'_> {
        crate::model::problem::Problem {
            graph: &self.graph,
            env: &*self.env,
            policy: &self.policy,
            gamma: self.spec.gamma,
            kappa_p: self.spec.kappa_p,
            kappa_r: self.spec.kappa_r,
            members: &self.members,
        }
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

    /// The graph alone (what a launcher needs to know how many processes to start).
    pub fn build_graph(&self) -> Result<Graph, ScenarioError> {
        build_graph(&self.graph)
    }

    /// Validates every value and builds the graph, environment and policy, for a runner in
    /// this process: a served model (`"kind": "served"`) is refused, it needs the env-server.
    pub fn build(&self) -> Result<Setup, ScenarioError> {
        if matches!(self.environment, EnvSpec::Served(_)) {
            return Err(err(
                "environment.kind",
                "`served`: the transition model answers over Zenoh, so only the env-server and \
                 the agents can run this scenario (launch/local.sh --model ..., README \
                 \"Bring your own problem\"); in-process commands need a built-in model",
            ));
        }
        self.build_with(no_custom_env)
    }

    /// `build`, with `custom` making the environments of `"kind": "custom"`.
    pub fn build_with(&self, custom: EnvFactory) -> Result<Setup, ScenarioError> {
        let s = self;
        if !(s.gamma > 0.0 && s.gamma < 1.0) {
            return Err(err("gamma", format!("must be in (0, 1), got {}", s.gamma)));
        }
        if s.kappa_r < 1 {
            return Err(err("kappa_r", "must be at least 1 (Assumption 6)"));
        }
        // Assumption 6 asks kappa_r <= kappa_p. kappa_p = 0 (independent policies) is the
        // paper's own ablation baseline with one-hop rewards, and the estimator stays
        // unbiased there, so it is allowed.
        if s.kappa_p > 0 && s.kappa_r > s.kappa_p {
            return Err(err(
                "kappa_r",
                format!(
                    "must not exceed kappa_p = {} (Assumption 6), got {}",
                    s.kappa_p, s.kappa_r
                ),
            ));
        }
        if !(s.policy_self_weight > 0.0 && s.policy_self_weight <= 1.0) {
            return Err(err(
                "policy_self_weight",
                format!("must be in (0, 1], got {}", s.policy_self_weight),
            ));
        }
        match s.step_size {
            StepSize::Constant { value } if !(value.is_finite() && value > 0.0) => {
                return Err(err(
                    "step_size.value",
                    format!("must be positive and finite, got {value}"),
                ));
            }
            StepSize::Harmonic { a, .. } if !(a.is_finite() && a > 0.0) => {
                return Err(err(
                    "step_size.a",
                    format!("must be positive and finite, got {a}"),
                ));
            }
            StepSize::Harmonic { b, .. } if !(b.is_finite() && b > -1.0) => {
                return Err(err(
                    "step_size.b",
                    format!("must be finite and above -1 (so b + t > 0), got {b}"),
                ));
            }
            _ => {}
        }
        if let Some(rate) = s.q_baseline.rate() {
            if !(rate > 0.0 && rate <= 1.0) {
                return Err(err(
                    "q_baseline.rate",
                    format!("must be in (0, 1], got {rate}"),
                ));
            }
        }
        if let Some((field, why)) = s.optimizer.invalid() {
            return Err(err(field, why));
        }
        if s.iterations == 0 {
            return Err(err("iterations", "must be at least 1"));
        }
        if let EstimatesSpec::LocalPushSum { radius: Some(r) } = s.estimates {
            if r < 2 * s.kappa_p {
                return Err(err(
                    "estimates.radius",
                    format!(
                        "must be at least 2 kappa_p = {} (agent i's gradient reads theta_j for j \
                         within 2 kappa_p hops), got {r}",
                        2 * s.kappa_p
                    ),
                ));
            }
        }
        let graph = build_graph(&s.graph)?;
        if s.membership.is_empty() {
            let n = graph.n();
            return s.build_on(graph, custom, n);
        }
        // Under membership changes every epoch is built over the universe of ids.
        let membership = crate::protocol::membership::Membership::scripted(&graph, &s.membership)
            .map_err(|e| err(&e.at, e.message))?;
        let first = membership.epochs()[0].clone();
        let universe = membership.universe();
        let g = first
            .graph(universe)
            .map_err(|e| err("membership", e.to_string()))?;
        let mut setup = s.build_on(g, custom, graph.n())?;
        setup.members = first.members;
        Ok(setup)
    }

    /// The membership of a run of this spec: its scripted changes over its graph.
    pub fn membership(&self) -> Result<crate::protocol::membership::Membership, ScenarioError> {
        let graph = build_graph(&self.graph)?;
        crate::protocol::membership::Membership::scripted(&graph, &self.membership)
            .map_err(|e| err(&e.at, e.message))
    }

    /// The schedule with a deployed run's decisions applied (`Membership::decided`).
    pub fn membership_decided(
        &self,
        decisions: &[crate::protocol::membership::Decision],
    ) -> Result<crate::protocol::membership::Membership, ScenarioError> {
        let graph = build_graph(&self.graph)?;
        crate::protocol::membership::Membership::decided(&graph, &self.membership, decisions)
            .map_err(|e| err(&e.at, e.message))
    }

    /// Membership changes (scripted, or decided during a deployed run) are supported for
    /// path_planning and tabular environments; the error names the one refused.
    pub fn check_changes_supported(&self) -> Result<(), ScenarioError> {
        let refused = match &self.environment {
            EnvSpec::Custom(_) => "custom",
            _ => return Ok(()),
        };
        Err(err(
            "membership",
            format!("membership changes are supported for path_planning, power_control, tabular and served environments, not yet for {refused}"),
        ))
    }

    /// Builds the environment and policy over `graph` (validated values).
    /// `scenario_n` is the scenario's own N (`graph` is over the universe of ids under
    /// membership changes).
    fn build_on(
        &self,
        graph: Graph,
        custom: EnvFactory,
        scenario_n: usize,
    ) -> Result<Setup, ScenarioError> {
        let s = self;
        let n = graph.n();
        let changing = !s.membership.is_empty() || !graph.is_connected();

        if changing {
            s.check_changes_supported()?;
        }
        let env: Box<dyn FactoredEnv> = match &s.environment {
            EnvSpec::PathPlanning(p) => Box::new(PathPlanning::new(
                path_planning_params(p, n, scenario_n)?,
                &graph,
                s.kappa_r,
            )),
            EnvSpec::PowerControl(p) => Box::new(PowerControl::new(
                power_control_params(p)?,
                &graph,
                s.kappa_r,
            )),
            EnvSpec::Tabular(t) => Box::new(
                Tabular::new(t, &graph, s.kappa_r)
                    .map_err(|e| err(&format!("environment.{}", e.field), e.message))?,
            ),
            EnvSpec::Served(m) => Box::new(
                crate::model::env::served::ServedEnv::new(m, &graph, s.kappa_r)
                    .map_err(|e| err("environment", e))?,
            ),
            EnvSpec::Custom(c) => {
                let env = custom(c, &graph, s.kappa_r).map_err(|e| err("environment", e))?;
                if env.n_agents() != n {
                    return Err(err(
                        "environment",
                        format!(
                            "the custom environment `{}` has {} agents, the graph {n}",
                            c.name,
                            env.n_agents()
                        ),
                    ));
                }
                env
            }
        };
        let features = feature_map(&s.features, &*env, n, scenario_n)?;
        let mut policy = CoupledSoftmax::new(
            &graph,
            s.kappa_p,
            s.policy_self_weight,
            env.n_states(),
            env.n_actions(),
        )
        .with_features(features);
        if (0..n).any(|i| env.valid_actions(i).is_some()) {
            let all = vec![true; env.n_actions()];
            let masks = (0..n)
                .map(|i| {
                    env.valid_actions(i)
                        .map_or_else(|| all.clone(), <[bool]>::to_vec)
                })
                .collect();
            policy = policy.with_valid_actions(masks);
        }
        let hash = fnv1a(&serde_json::to_string(s).expect("a spec serialises"));
        Ok(Setup {
            spec: s.clone(),
            graph,
            env,
            policy,
            hash: format!("{hash:016x}"),
            members: (0..n).collect(),
            first: 1,
            start_theta: Default::default(),
            custom,
        })
    }
}

/// The feature map of `spec` over `env`'s states, for the `n` ids of the graph (the
/// scenario's `scenario_n`, or the universe under membership changes).
fn feature_map(
    spec: &FeatureSpec,
    env: &dyn FactoredEnv,
    n: usize,
    scenario_n: usize,
) -> Result<FeatureMap, ScenarioError> {
    let ns = env.n_states();
    let names = || {
        let mut known = vec!["`one_hot` (tables)".to_string()];
        known.extend(
            env.feature_names()
                .into_iter()
                .map(|(n, what)| format!("`{n}` ({what})")),
        );
        known.join(", ")
    };
    let table = |m: &[Vec<Vec<f64>>], field: &str| {
        FeatureMap::from_matrices(n, ns, m).map_err(|e| err(field, e.0))
    };
    match spec {
        FeatureSpec::OneHot => Ok(FeatureMap::one_hot(ns)),
        FeatureSpec::Named(name) => env.named_features(name).ok_or_else(|| {
            err(
                "features",
                format!(
                    "no feature map `{name}` for {}; known: {}, or a matrix \
                     ({{\"matrix\": [[...]]}}, one row per state)",
                    env.name(),
                    names()
                ),
            )
        }),
        FeatureSpec::Matrix(m) => table(std::slice::from_ref(m), "features.matrix"),
        FeatureSpec::Matrices(ms) => {
            if ms.len() != scenario_n {
                return Err(err(
                    "features.matrices",
                    format!(
                        "{} matrices, the scenario has {scenario_n} agents (one each; or give \
                         one `matrix` for all)",
                        ms.len()
                    ),
                ));
            }
            if n != scenario_n {
                return Err(err(
                    "features.matrices",
                    "one matrix per agent cannot follow membership changes (a new id has \
                     none); give one `matrix` for all",
                ));
            }
            table(ms, "features.matrices")
        }
    }
}

fn build_graph(g: &GraphSpec) -> Result<Graph, ScenarioError> {
    let built = match g {
        GraphSpec::Edges { n, edges } => Graph::from_edges(*n, edges),
        GraphSpec::Ring { n } => Graph::ring(*n),
        GraphSpec::Line { n } => Graph::line(*n),
        GraphSpec::Grid { rows, cols } => Graph::grid(*rows, *cols),
        GraphSpec::Prism { k } => Graph::prism(*k),
        GraphSpec::RandomGeometric {
            n,
            radius,
            seed,
            bridge,
        } => {
            if !(radius.is_finite() && *radius > 0.0) {
                return Err(err(
                    "graph.radius",
                    format!("must be positive and finite, got {radius}"),
                ));
            }
            Graph::geometric(*n, *radius, *seed, *bridge)
        }
    };
    built.map_err(|e| err("graph", e.to_string()))
}

fn non_negative(field: &str, x: f64) -> Result<f64, ScenarioError> {
    if x.is_finite() && x >= 0.0 {
        Ok(x)
    } else {
        Err(err(
            field,
            format!("must be non-negative and finite, got {x}"),
        ))
    }
}

fn path_planning_params(
    p: &PathPlanningSpec,
    n: usize,
    collision_n: usize,
) -> Result<PathPlanningParams, ScenarioError> {
    let names: Vec<String> = p.locations.iter().map(|l| l.name.clone()).collect();
    if names.is_empty() {
        return Err(err("environment.locations", "the map has no locations"));
    }
    for (k, name) in names.iter().enumerate() {
        if names[..k].contains(name) {
            return Err(err(
                &format!("environment.locations[{k}].name"),
                format!("location `{name}` is defined twice"),
            ));
        }
    }
    let index = |field: &str, name: &str| {
        names
            .iter()
            .position(|x| x == name)
            .ok_or_else(|| err(field, format!("no location is named `{name}`")))
    };
    let mut out = Vec::new();
    for (k, loc) in p.locations.iter().enumerate() {
        if loc.out.len() > 2 {
            return Err(err(
                &format!("environment.locations[{k}].out"),
                format!(
                    "location `{}` has {} out-edges; actions 1 and 2 reach at most 2",
                    loc.name,
                    loc.out.len()
                ),
            ));
        }
        let targets = loc
            .out
            .iter()
            .enumerate()
            .map(|(e, t)| index(&format!("environment.locations[{k}].out[{e}]"), t))
            .collect::<Result<Vec<_>, _>>()?;
        out.push(targets);
    }
    let destination = index("environment.destination", &p.destination)?;
    if !out[destination].is_empty() {
        return Err(err(
            "environment.destination",
            format!("the destination `{}` must have no out-edges", p.destination),
        ));
    }
    if p.starts.is_empty() {
        return Err(err(
            "environment.starts",
            "needs at least one start location",
        ));
    }
    let cycle = p
        .starts
        .iter()
        .enumerate()
        .map(|(k, s)| index(&format!("environment.starts[{k}]"), s))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(PathPlanningParams {
        map: LocationMap {
            names,
            out,
            destination,
        },
        starts: (0..n).map(|k| cycle[k % cycle.len()]).collect(),
        r_eps: non_negative("environment.r_eps", p.r_eps)?,
        w_c: non_negative("environment.w_c", p.w_c)?,
        arrival_is_free: p.arrival_is_free,
        collision_n,
    })
}

fn power_control_params(p: &PowerControlSpec) -> Result<PowerControlParams, ScenarioError> {
    if p.p_max < 1 {
        return Err(err("environment.p_max", "must be at least 1"));
    }
    let (low, high) = p.cross_gain;
    non_negative("environment.cross_gain[0]", low)?;
    non_negative("environment.cross_gain[1]", high)?;
    if low > high {
        return Err(err(
            "environment.cross_gain",
            format!("needs low <= high, got [{low}, {high}]"),
        ));
    }
    if !(p.sigma.is_finite() && p.sigma > 0.0) {
        return Err(err(
            "environment.sigma",
            format!("must be positive and finite, got {}", p.sigma),
        ));
    }
    if p.initial_power > p.p_max {
        return Err(err(
            "environment.initial_power",
            format!(
                "must be at most p_max = {}, got {}",
                p.p_max, p.initial_power
            ),
        ));
    }
    Ok(PowerControlParams {
        p_max: p.p_max,
        direct_gain: non_negative("environment.direct_gain", p.direct_gain)?,
        cross_gain_low: low,
        cross_gain_high: high,
        gain_seed: p.gain_seed,
        sigma: p.sigma,
        u: non_negative("environment.u", p.u)?,
        initial_power: p.initial_power,
    })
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
