//! The built scenario of one epoch: what the cores, the runners and the evaluators read.

use super::build::build_graph;
use super::{err, EnvFactory, ScenarioError, ScenarioSpec};
use crate::model::env::FactoredEnv;
use crate::model::graph::Graph;
use crate::model::policy::CoupledSoftmax;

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
    pub(super) custom: EnvFactory,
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
        // Every id a member (the members are distinct ids of 0..U): no search (this is
        // asked for every action the env-server files).
        if self.members.len() == self.n() {
            return i < self.n();
        }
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
    /// theta_{i,1}: the scenario's `initial_theta` row i, else 0 (ids beyond its rows 0).
    pub fn initial_row(&self, i: usize) -> Vec<f64> {
        match self
            .spec
            .initial_theta
            .as_ref()
            .and_then(|rows| rows.get(i))
        {
            Some(row) => row.clone(),
            None => vec![0.0; self.dim()],
        }
    }
    /// theta_1 of the run (row i = `initial_row(i)`).
    pub fn initial_params(&self) -> crate::model::params::Params {
        crate::model::params::Params::from_rows(
            &(0..self.n())
                .map(|i| self.initial_row(i))
                .collect::<Vec<_>>(),
        )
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
    /// (kappa_p, every step?, critic?): what a relay message must carry.
    pub fn estimator_shape(&self) -> (u32, bool, bool) {
        let s = &self.spec;
        (
            s.kappa_p,
            s.gradient_estimator.every_step(),
            s.critic.is_some(),
        )
    }

    /// Agent l's fresh critic q_l (scenario field `critic`), None without one.
    pub fn new_critic(&self, l: usize) -> Option<crate::learn::critic::Critic> {
        let spec = self.spec.critic?;
        let (features, na) = (self.policy.features().clone(), self.policy.n_actions());
        Some(crate::learn::critic::Critic::new(spec, l, features, na))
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
        self.problem().reward_radius()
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
