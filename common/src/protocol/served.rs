//! A transition model served by another process (any language) over Zenoh: the scenario's
//! `"environment": {"kind": "served", ...}` and the model protocol.
//!
//! The env-server keeps every protocol duty and every random draw. For each draw the model
//! may need it offers `uniforms`, the next values of its keyed env stream (`rng`), and the
//! model answers how many it `used`, in order; the env-server then advances its stream by that
//! many. So a served model is deterministic given the query, a crash replays exactly, and a
//! model that uses one uniform per random outcome by inverse CDF (as `rng::sample_outcome`
//! does) reproduces a built-in model bit for bit (`reference_answer`, tools/serve_model.py).
//!
//! Queries (JSON, on `<prefix>/<run>/model/<kind>`):
//! - `model/info`: `ModelHello` (the graph and the scenario's params) -> `ModelInfo` (the
//!   model's sizes, checked against the scenario);
//! - `model/reset`: `ModelQuery` with no actions -> `ModelReply` with `next` = s_0 ~ rho;
//! - `model/step`: `ModelQuery` (s_tau, a_tau) -> `ModelReply` (r_tau, s_{tau+1}).
//!
//! A model over states that are not enumerable (`n_features` in the scenario) holds its
//! states itself: its queries carry no `states`, and it answers `features` =
//! phi_i(s_{i,tau+1}) (phi_i(s_{i,0}) for a reset), F numbers per agent, instead of `next`.
//!
//! A model asked `reset` or `step` before any `info` (a process restarted since the hello)
//! answers an error containing `NOT_GREETED`: the env-server then greets it and asks it the
//! episode again from its reset (net/src/model.rs), whether or not it heard that the model left.

use crate::learn::estimator;
use crate::model::env::served::ServedEnv;
use crate::model::env::FactoredEnv;
use crate::model::rng;
use serde::{Deserialize, Serialize};

/// In a model's error answer: it has not been asked `model/info` (it restarted since).
pub const NOT_GREETED: &str = "not greeted";

/// The first query of a run (`model/info`): what the model may want to know of the problem.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelHello {
    pub run: String,
    pub scenario: String,
    pub n_agents: usize,
    /// The graph's edges, i < j.
    pub edges: Vec<(usize, usize)>,
    pub kappa_r: u32,
    pub params: serde_json::Value,
}

/// The model's answer to `ModelHello`: `n_states`, or `n_features` for a model that answers
/// feature vectors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub n_agents: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_states: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_features: Option<usize>,
    pub n_actions: usize,
}

/// Checks the model's sizes against the scenario's (`n` ids); the error names them all.
pub fn check_info(env: &ServedEnv, n: usize, info: &ModelInfo) -> Result<(), String> {
    let want = ModelInfo {
        n_agents: n,
        n_states: env.n_features.is_none().then_some(env.n_states),
        n_features: env.n_features,
        n_actions: env.n_actions(),
    };
    if *info == want {
        return Ok(());
    }
    let sizes = |m: &ModelInfo| {
        let space = match (m.n_states, m.n_features) {
            (Some(s), None) => format!("{s} states"),
            (None, Some(f)) => format!("feature vectors of {f}"),
            (Some(s), Some(f)) => format!("{s} states and feature vectors of {f}"),
            (None, None) => "neither n_states nor n_features".into(),
        };
        format!("{} agents, {space} and {} actions", m.n_agents, m.n_actions)
    };
    Err(format!(
        "the model has {}; the scenario {}",
        sizes(info),
        sizes(&want)
    ))
}

/// One question to the model: the initial states of iteration t's episode (`states` and
/// `actions` empty, on `model/reset`), or step tau's rewards and next states (`model/step`;
/// `states` empty for a model that answers feature vectors: it holds them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelQuery {
    pub iteration: u64,
    /// tau (0 for a reset).
    pub step: u64,
    pub states: Vec<usize>,
    pub actions: Vec<usize>,
    /// The next values of the env stream, in [0, 1); the model uses a prefix of them.
    pub uniforms: Vec<f64>,
    /// Under membership changes: the epoch this iteration runs under (its members, and the
    /// edges among them that make the reward scopes N^{kappa_r}_i); `states`, `actions` and
    /// the answer cover every id 0..U of the run (ids that are not members are isolated).
    /// Absent while the graph is the one `ModelHello` gave.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epoch: Option<crate::protocol::membership::Epoch>,
    /// With `epoch`: U, the number of ids (it grows when a new id joins).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub universe: Option<usize>,
}

impl ModelQuery {
    pub fn is_reset(&self) -> bool {
        self.actions.is_empty()
    }
    /// The key chunk it is asked on.
    pub fn kind(&self) -> &'static str {
        if self.is_reset() {
            "reset"
        } else {
            "step"
        }
    }
    /// "iteration t step tau" or "the reset of iteration t", for errors.
    pub fn describe(&self) -> String {
        if self.is_reset() {
            format!("the reset of iteration {}", self.iteration)
        } else {
            format!("iteration {} step {}", self.iteration, self.step)
        }
    }
}

/// The model's answer to a `ModelQuery`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelReply {
    /// r_{i,tau} (empty for a reset).
    #[serde(default)]
    pub rewards: Vec<f64>,
    /// s_{i,tau+1} (s_{i,0} for a reset); absent from a model that answers feature vectors.
    #[serde(default)]
    pub next: Vec<usize>,
    /// phi_i(s_{i,tau+1}), F numbers per agent, from a model that answers feature vectors
    /// (absent otherwise).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub features: Vec<Vec<f64>>,
    /// How many of the uniforms it used (a prefix).
    pub used: usize,
}

/// Checks a reply against its query; the error names the field and the agent.
pub fn check_reply(env: &ServedEnv, q: &ModelQuery, r: &ModelReply) -> Result<(), String> {
    let n = env.n;
    let what = q.describe();
    let want_rewards = if q.is_reset() { 0 } else { n };
    if r.rewards.len() != want_rewards {
        return Err(format!(
            "the model's reply to {what}: field `rewards` has {} values, expected {want_rewards}",
            r.rewards.len()
        ));
    }
    if r.used > q.uniforms.len() {
        return Err(format!(
            "the model's reply to {what}: field `used` is {}, but {} uniforms were offered",
            r.used,
            q.uniforms.len()
        ));
    }
    match env.n_features {
        Some(f) => check_vectors(r, n, f, &what)?,
        None => check_states(env, r, &what)?,
    }
    let bound = env.bound * (1.0 + 1e-9);
    if let Some(i) = r
        .rewards
        .iter()
        .position(|x| !x.is_finite() || x.abs() > bound)
    {
        return Err(format!(
            "the model's reply to {what}: field `rewards[{i}]`: agent {i}'s reward {} is outside [-{b}, {b}] (reward_bound)",
            r.rewards[i],
            b = env.bound
        ));
    }
    Ok(())
}

/// The reply of a model that answers states: N of them, each in 0..|S|, no vectors.
fn check_states(env: &ServedEnv, r: &ModelReply, what: &str) -> Result<(), String> {
    let n = env.n;
    if !r.features.is_empty() {
        return Err(format!(
            "the model's reply to {what}: field `features`, but the scenario's model answers states (`n_states`; give `n_features` for vectors)"
        ));
    }
    if r.next.len() != n {
        return Err(format!(
            "the model's reply to {what}: field `next` has {} states, expected {n}",
            r.next.len()
        ));
    }
    if let Some(i) = r.next.iter().position(|&s| s >= env.n_states) {
        return Err(format!(
            "the model's reply to {what}: field `next[{i}]`: agent {i}'s state {} is outside 0..{}",
            r.next[i], env.n_states
        ));
    }
    Ok(())
}

/// The reply of a model that answers feature vectors: no states, N vectors of F finite
/// numbers.
fn check_vectors(r: &ModelReply, n: usize, f: usize, what: &str) -> Result<(), String> {
    if !r.next.is_empty() {
        return Err(format!(
            "the model's reply to {what}: field `next`, but the scenario's model answers feature vectors (`n_features`): give `features`"
        ));
    }
    if r.features.len() != n {
        return Err(format!(
            "the model's reply to {what}: field `features` has {} vectors, expected {n}",
            r.features.len()
        ));
    }
    for (i, phi) in r.features.iter().enumerate() {
        if phi.len() != f {
            return Err(format!(
                "the model's reply to {what}: field `features[{i}]`: agent {i}'s vector has {} values, expected F = {f} (n_features)",
                phi.len()
            ));
        }
        if let Some(x) = phi.iter().find(|x| !x.is_finite()) {
            return Err(format!(
                "the model's reply to {what}: field `features[{i}]`: agent {i}'s vector holds {x}"
            ));
        }
    }
    Ok(())
}

/// The model protocol answered by a built-in environment, one uniform per random outcome by
/// inverse CDF in agent order: exactly the draws `estimator::initial_states` and
/// `estimator::env_step` make, so serving a model this way is bit-identical to building it in.
/// The reference for model servers in other languages (tools/serve_model.py does the same).
pub fn reference_answer(env: &dyn FactoredEnv, q: &ModelQuery) -> ModelReply {
    let mut used = 0;
    let draw = |dist: &[(usize, f64)]| {
        rng::outcome(
            || {
                used += 1;
                q.uniforms[used - 1]
            },
            dist,
        )
    };
    if q.is_reset() {
        let next = estimator::initial_states_by(env, draw);
        return ModelReply {
            rewards: vec![],
            next,
            features: vec![],
            used,
        };
    }
    let (mut rewards, mut next) = (Vec::new(), Vec::new());
    let mut local = Vec::new();
    estimator::env_step_by(
        env,
        &q.states,
        &q.actions,
        draw,
        &mut rewards,
        &mut next,
        &mut local,
    );
    ModelReply {
        rewards,
        next,
        features: vec![],
        used,
    }
}
