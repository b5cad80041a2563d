//! One epoch's problem as the estimators and the exact evaluator read it (a view of the
//! built scenario, `protocol::scenario::Setup::problem`).

use crate::model::env::FactoredEnv;
use crate::model::graph::Graph;
use crate::model::policy::CoupledSoftmax;

#[derive(Clone, Copy)]
pub struct Problem<'a> {
    pub graph: &'a Graph,
    pub env: &'a dyn FactoredEnv,
    pub policy: &'a CoupledSoftmax,
    /// The discount factor gamma in (0, 1).
    pub gamma: f64,
    /// The policy coupling radius kappa_p.
    pub kappa_p: u32,
    /// The reward coupling radius kappa_r (Assumption 6).
    pub kappa_r: u32,
    /// The members of the epoch, sorted: their number is the N of eq. (16) and of J.
    pub members: &'a [usize],
}

impl Problem<'_> {
    /// The relay radius kappa_p + kappa_r: rewards come from N^{kappa_p + kappa_r}_i.
    pub fn reward_radius(&self) -> u32 {
        self.kappa_p + self.kappa_r
    }

    /// N of eq. (16): the number of members.
    pub fn n_members(&self) -> usize {
        self.members.len()
    }
}
