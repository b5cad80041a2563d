//! A served environment as the agents and the env-server's core see it: its sizes, reward
//! scopes and bound, without its model, which answers over Zenoh in another process (the
//! queries: `protocol::served`).

use super::{FactoredEnv, LocalPair, RewardForm};
use crate::model::graph::Graph;
use serde::{Deserialize, Serialize};

/// `{"kind": "served", "n_states": S, "n_actions": A, "reward_bound": R, "params": {...}}`:
/// what the agents must know of the model (the sizes of their policy tables and the bound
/// they check rewards against); `params` go to the model in `ModelHello`. A model over
/// states that are not enumerable gives `"n_features": F` instead of `n_states`: it answers
/// a feature vector phi_j(s_j) in R^F per agent and step, and holds its state itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServedEnvSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_states: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_features: Option<usize>,
    pub n_actions: usize,
    /// R of Assumption 2: every reward the model answers must satisfy |r_i| <= R.
    pub reward_bound: f64,
    /// Per agent, its valid actions (a signal with fewer phases than n_actions); absent: all.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub valid_actions: Option<Vec<Vec<usize>>>,
    /// Uniform draws offered per query (default: N, one per agent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uniforms: Option<usize>,
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub params: serde_json::Value,
}

/// The shape of a served environment, without its model: the agents' view of it.
pub struct ServedEnv {
    pub(crate) n: usize,
    pub(crate) n_states: usize,
    /// F of a model that answers feature vectors (None: it answers state indices).
    pub(crate) n_features: Option<usize>,
    n_actions: usize,
    pub(crate) bound: f64,
    uniforms: usize,
    scope: Vec<Vec<usize>>,
    valid: Option<Vec<Vec<bool>>>,
}

impl ServedEnv {
    pub fn new(spec: &ServedEnvSpec, graph: &Graph, kappa_r: u32) -> Result<ServedEnv, String> {
        let n_states = match (spec.n_states, spec.n_features) {
            (Some(s), None) => s,
            (None, Some(_)) => 0,
            (Some(_), Some(_)) => {
                return Err("give `n_states` (the model answers state indices) or `n_features` (it answers a feature vector per agent), not both"
                    .into())
            }
            (None, None) => {
                return Err("give `n_states` (the model answers state indices) or `n_features` (it answers a feature vector per agent)"
                    .into())
            }
        };
        if spec.n_actions == 0 || spec.n_features == Some(0) || spec.n_states == Some(0) {
            return Err("n_states, n_features and n_actions must be at least 1".into());
        }
        if !(spec.reward_bound.is_finite() && spec.reward_bound > 0.0) {
            return Err(format!(
                "reward_bound must be positive and finite, got {}",
                spec.reward_bound
            ));
        }
        let n = graph.n();
        let uniforms = spec.uniforms.unwrap_or(n);
        if uniforms > 1 << 20 {
            return Err(format!("uniforms: {uniforms} per query is too many"));
        }
        let valid = match &spec.valid_actions {
            None => None,
            Some(lists) if lists.len() != n => {
                return Err(format!(
                    "valid_actions: {} lists for {n} agents (one per agent)",
                    lists.len()
                ))
            }
            Some(lists) => Some(
                lists
                    .iter()
                    .enumerate()
                    .map(|(i, l)| super::action_mask(l, spec.n_actions, i))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|m| format!("valid_actions: {m}"))?,
            ),
        };
        Ok(ServedEnv {
            n,
            n_states,
            n_features: spec.n_features,
            n_actions: spec.n_actions,
            bound: spec.reward_bound,
            uniforms,
            scope: (0..n).map(|i| graph.k_hop(i, kappa_r)).collect(),
            valid,
        })
    }

    /// Uniform draws offered per query.
    pub fn uniforms(&self) -> usize {
        self.uniforms
    }

    /// F, when the model answers feature vectors instead of state indices.
    pub fn n_features(&self) -> Option<usize> {
        self.n_features
    }
}

const NOT_HERE: &str = "a served environment's model lives in another process (env_core asks it)";

impl FactoredEnv for ServedEnv {
    fn name(&self) -> &'static str {
        "served"
    }
    fn n_agents(&self) -> usize {
        self.n
    }
    fn n_states(&self) -> usize {
        self.n_states
    }
    fn n_actions(&self) -> usize {
        self.n_actions
    }
    fn initial(&self, _i: usize) -> &[(usize, f64)] {
        unreachable!("{NOT_HERE}")
    }
    fn transition(&self, _i: usize, _s: usize, _a: usize) -> &[(usize, f64)] {
        unreachable!("{NOT_HERE}")
    }
    fn reward_scope(&self, i: usize) -> &[usize] {
        &self.scope[i]
    }
    fn reward_form(&self) -> RewardForm {
        RewardForm::General
    }
    fn reward(&self, _i: usize, _local: &[LocalPair]) -> f64 {
        unreachable!("{NOT_HERE}")
    }
    fn reward_bound(&self) -> f64 {
        self.bound
    }
    fn served(&self) -> Option<&ServedEnv> {
        Some(self)
    }
    fn valid_actions(&self, i: usize) -> Option<&[bool]> {
        self.valid.as_ref().map(|v| &v[i][..])
    }
}
