//! Factored environments (paper Section III-A): local state and action spaces, local
//! transitions P_i(s'_i | s_i, a_i), rewards r_i over the kappa_r-hop neighbourhood
//! (Assumption 6) and the initial distribution rho = prod_i rho_i.

pub mod path_planning;
pub mod power_control;
pub mod served;
pub mod tabular;

/// A local (state, action) pair z_i = (s_i, a_i).
pub type LocalPair = (usize, usize);

/// How a reward reads its neighbourhood. The exact evaluator (scenarios.md section 5)
/// uses it to take the expectation over the product of per-agent marginals cheaply.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RewardForm {
    /// r_i = unary(i, z_i) + sum_{j in N^kr_i, j != i} pairwise(i, j, z_i, z_j).
    Pairwise,
    /// r_i reads only the states s_j, j in N^kr_i (actions ignored).
    StatesOnly,
    /// r_i is any function of (s_j, a_j), j in N^kr_i.
    General,
}

/// One factored environment. All agents share |S| and |A|; states and actions are indices.
pub trait FactoredEnv: Send + Sync {
    /// Short name used in logs and run folders.
    fn name(&self) -> &'static str;
    fn n_agents(&self) -> usize;
    /// |S_i|.
    fn n_states(&self) -> usize;
    /// |A_i|.
    fn n_actions(&self) -> usize;
    /// rho_i as (state, probability) pairs.
    fn initial(&self, i: usize) -> &[(usize, f64)];
    /// P_i(. | s, a) as (next state, probability) pairs.
    fn transition(&self, i: usize, s: usize, a: usize) -> &[(usize, f64)];
    /// N^{kappa_r}_i, sorted, including i: the agents whose (s, a) r_i reads.
    fn reward_scope(&self, i: usize) -> &[usize];
    fn reward_form(&self) -> RewardForm;
    /// r_i(s_{N^kr_i}, a_{N^kr_i}); `local[k]` is the pair of agent `reward_scope(i)[k]`.
    fn reward(&self, i: usize, local: &[LocalPair]) -> f64;
    /// For `RewardForm::Pairwise`: the part of r_i that reads z_i alone.
    fn unary(&self, _i: usize, _z: LocalPair) -> f64 {
        unreachable!("unary() is only defined for RewardForm::Pairwise")
    }
    /// For `RewardForm::Pairwise`: the part of r_i that reads z_i and z_j (j != i).
    fn pairwise(&self, _i: usize, _j: usize, _zi: LocalPair, _zj: LocalPair) -> f64 {
        unreachable!("pairwise() is only defined for RewardForm::Pairwise")
    }
    /// A bound R on |r_i| (Assumption 2), used to check inputs and size tests.
    fn reward_bound(&self) -> f64;
    /// The feature maps this environment names for the scenario field `features`, besides
    /// `one_hot` (which every environment has): `(name, what it measures)`.
    fn feature_names(&self) -> Vec<(&'static str, &'static str)> {
        Vec::new()
    }
    /// The map of one of `feature_names`; None for a name it does not know.
    fn named_features(&self, _name: &str) -> Option<crate::model::features::FeatureMap> {
        None
    }
    /// Agent i's valid actions (`mask[a]`), if not every action is open to it: the policy's
    /// softmax runs over these only, and an action outside them is refused as input.
    fn valid_actions(&self, _i: usize) -> Option<&[bool]> {
        None
    }
    /// A served environment (its model answers over Zenoh, `served`); None for models in
    /// this process.
    fn served(&self) -> Option<&served::ServedEnv> {
        None
    }
}

/// The mask of agent i's valid actions from their list (`valid_actions` of a scenario): each
/// in 0..n_actions, none twice, at least one. The one check of such a list.
pub fn action_mask(list: &[usize], n_actions: usize, i: usize) -> Result<Vec<bool>, String> {
    if list.is_empty() {
        return Err(format!("agent {i}: needs at least one action"));
    }
    let mut mask = vec![false; n_actions];
    for &x in list {
        if x >= n_actions {
            return Err(format!(
                "agent {i}: action {x} is outside 0..{n_actions} (n_actions)"
            ));
        }
        if std::mem::replace(&mut mask[x], true) {
            return Err(format!("agent {i}: action {x} is listed twice"));
        }
    }
    Ok(mask)
}

/// r_i for a pairwise environment, built from its unary and pairwise parts in scope order:
/// the single definition that both the simulator and the exact evaluator read.
pub fn pairwise_reward<E: FactoredEnv + ?Sized>(env: &E, i: usize, local: &[LocalPair]) -> f64 {
    let scope = env.reward_scope(i);
    let me = scope
        .iter()
        .position(|&j| j == i)
        .expect("reward scope contains i");
    let mut r = env.unary(i, local[me]);
    for (k, &j) in scope.iter().enumerate() {
        if j != i {
            r += env.pairwise(i, j, local[me], local[k]);
        }
    }
    r
}

/// The local pairs of `i`'s reward scope, read from global states and actions.
pub fn gather_local(
    env: &dyn FactoredEnv,
    i: usize,
    states: &[usize],
    actions: &[usize],
    out: &mut Vec<LocalPair>,
) {
    out.clear();
    out.extend(env.reward_scope(i).iter().map(|&j| (states[j], actions[j])));
}
