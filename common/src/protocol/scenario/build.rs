//! Every value of a spec checked, and the graph, environment, feature map and policy built
//! from it (`ScenarioSpec::build`).

use super::*;
use crate::model::env::path_planning::{LocationMap, PathPlanning, PathPlanningParams};
use crate::model::env::power_control::{PowerControl, PowerControlParams};
use crate::model::env::tabular::Tabular;
use crate::model::features::FeatureMap;
use crate::model::policy::CoupledSoftmax;

impl ScenarioSpec {
    /// The graph alone (what a launcher needs to know how many processes to start).
    pub fn build_graph(&self) -> Result<Graph, ScenarioError> {
        build_graph(&self.graph)
    }

    /// Validates every value and builds the graph, environment and policy, for a runner in
    /// this process: a served model (`"kind": "served"`) is refused, it needs the env-server
    /// or `dscp run`'s session to the model (they call `build_with`).
    pub fn build(&self) -> Result<Setup, ScenarioError> {
        if matches!(self.environment, EnvSpec::Served(_)) {
            return Err(err(
                "environment.kind",
                "`served`: the transition model answers over Zenoh, so only the deployment \
                 (launch/local.sh --model ...) and `dscp run` (--model ...) can run this \
                 scenario (docs/PROBLEMS.md, \"Bring your own problem\"); the other in-process \
                 commands need a built-in model",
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
        if let Some(c) = &s.critic {
            if let Some((field, why)) = c.invalid() {
                return Err(err(field, why));
            }
            if !s.gradient_estimator.every_step() {
                return Err(err(
                    "critic",
                    "the critic's lambda-returns replace the every-step estimator's Q-hats: \
                     set \"gradient_estimator\": \"every_step\"",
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
    pub(super) fn build_on(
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
        let observed = env.served().and_then(|m| m.n_features());
        let features = match observed {
            None => feature_map(&s.features, &*env, n, scenario_n)?,
            Some(f) => observed_map(s, f)?,
        };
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
        if s.action_features {
            policy = policy
                .with_action_features()
                .map_err(|e| err("action_features", e))?;
        }
        if let Some(rows) = &s.initial_theta {
            let d = policy.dim();
            if rows.len() != scenario_n {
                return Err(err(
                    "initial_theta",
                    format!("{} rows for {scenario_n} agents", rows.len()),
                ));
            }
            if let Some((i, r)) = rows
                .iter()
                .enumerate()
                .find(|(_, r)| r.len() != d || r.iter().any(|x| !x.is_finite()))
            {
                return Err(err(
                    &format!("initial_theta[{i}]"),
                    format!(
                        "must be d = {d} finite numbers (F |A|, or F / |A| with action features), got {} values",
                        r.len()
                    ),
                ));
            }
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

/// The map of a served model that answers feature vectors (F = `n_features`): no map to
/// choose, and no baseline that keys a mean by a state index.
fn observed_map(s: &ScenarioSpec, n_features: usize) -> Result<FeatureMap, ScenarioError> {
    if !s.features.is_one_hot() {
        return Err(err(
            "features",
            "the served model answers feature vectors itself (`n_features`), so there is no \
             map to choose: leave `features` out",
        ));
    }
    if let QBaseline::StateValues { .. }
    | QBaseline::ActionValues { .. }
    | QBaseline::RewardProfiles { .. } = s.q_baseline
    {
        return Err(err(
            "q_baseline",
            format!(
                "`{}` keeps a mean per state index, and a model that answers feature vectors \
                 has none; use `linear_values` (b = w . phi(s)), `running_mean` or `none`",
                serde_json::to_value(s.q_baseline).expect("serialises")["kind"]
                    .as_str()
                    .unwrap_or("?")
            ),
        ));
    }
    Ok(FeatureMap::Observed { n_features })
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

pub(super) fn build_graph(g: &GraphSpec) -> Result<Graph, ScenarioError> {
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
