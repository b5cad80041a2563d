//! Baselines b_i subtracted from Q-hat in eq. (18) (beyond the paper; absent = the paper's
//! estimator). Why it stays unbiased: b_i is fixed before the sample and reads at most the
//! states s_{T1}, the horizon T2 and (in term j, with `ActionValues`) the actions a_{k,T1} of
//! the other agents k != j, never a_{j,T1}; given s_{T1}, a_{j,T1} is independent of all of
//! them and E[grad log pi_j(a_j | s) | s] = 0, so E[b grad log pi_j] = 0 term by term. Its only
//! effect is the spread: Q-hat on path planning is a large number of one sign whose size
//! depends mostly on where the agents are at T1 and on T2 (docs/VARIANCE_REDUCTION.md).

use crate::learn::estimator::{q_hat, Subtract};
use crate::model::features::FeatureMap;
use serde::{Deserialize, Serialize};

/// The scenario field `q_baseline`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum QBaseline {
    /// The paper's estimator.
    #[default]
    None,
    /// b_i <- b_i + rate (Q-hat_i - b_i) after each iteration (b_i = 0 at the start).
    RunningMean { rate: f64 },
    /// b_i(s_{T1}) = c_i + sum_{j in N^{kappa_p}_i} V^i_j(s_{j,T1}): V^i_j(s) is agent i's
    /// running mean of agent j's share of Q-hat_i (eq. 16 restricted to r_j) over the earlier
    /// iterations with s_{j,T1} = s, c_i that of the shares of N^{kappa_p+kappa_r}_i outside
    /// N^{kappa_p}_i. Each mean averages its first 1/rate samples, then moves at `rate`.
    StateValues { rate: f64 },
    /// One baseline per term j of g-hat (an action-dependent factorized baseline):
    /// b_{i,j} = c_i + V^i_j(s_{j,T1}) + sum_{k in N^{kappa_p}_i, k != j} Q^i_k(s_{k,T1}, a_{k,T1}),
    /// Q^i_k(s, a) agent i's running mean of k's share over the earlier iterations with
    /// (s_{k,T1}, a_{k,T1}) = (s, a). Term j's baseline reads the other agents' actions but
    /// never a_j, which given s is independent of them, so it stays unbiased.
    ActionValues { rate: f64 },
    /// b_i(s_{T1}, T2) = (1/N) sum_{tau=0}^{T2} gamma^{tau/2} [sum_{j in N^{kappa_p}_i}
    /// rho^i_j(s_{j,T1}, tau) + rho^i_rest(tau)]: rho^i_j(s, tau) is agent i's running mean of
    /// r_{j,T1+tau} over the earlier iterations with s_{j,T1} = s (tau capped at H - 1, with
    /// P(T2 >= H) <= 1 %), rho^i_rest(tau) that of the summed rewards of the rest of
    /// N^{kappa_p+kappa_r}_i. This is E[Q-hat_i | s_{T1}, T2] when each agent's rewards
    /// depend on its own state at T1 only. T2 is drawn independently of everything else, so
    /// b_i may read it (every agent knows it: its reward rows have T2 + 1 entries).
    RewardProfiles { rate: f64 },
    /// Beyond the tables: b_i(s_{T1}) = c_i + sum_{j in N^{kappa_p}_i} w^i_j . phi_j(s_{j,T1}),
    /// `StateValues` with each V^i_j linear in the features (`model::features`): w^i_j is
    /// fitted to agent j's share of Q-hat_i on the earlier iterations by normalised least
    /// mean squares, w += rate (share - w . phi) phi / |phi|^2 (for the one-hot map, V(s)
    /// moves at `rate` towards each share, as `StateValues` does after its first 1/rate
    /// samples). It reads states only, so the estimator stays unbiased.
    LinearValues { rate: f64 },
}

impl QBaseline {
    pub fn rate(&self) -> Option<f64> {
        match *self {
            QBaseline::None => None,
            QBaseline::RunningMean { rate }
            | QBaseline::StateValues { rate }
            | QBaseline::ActionValues { rate }
            | QBaseline::RewardProfiles { rate }
            | QBaseline::LinearValues { rate } => Some(rate),
        }
    }
}

/// The durable part of agent i's baseline (kept in its checkpoint), for agents j_k, the k-th
/// of N^{kappa_p}_i:
/// - `StateValues`: `values[k * n_states + s]` is V^i_{j_k}(s);
/// - `ActionValues`: the same, then Q^i_{j_k}(s, a) at `n_v + (k * n_states + s) * n_actions
///   + a` (n_v = |N^{kappa_p}_i| n_states);
/// - `RewardProfiles`: rho^i_{j_k}(s, tau) at `(k * n_states + s) * H + tau`, then
///   rho^i_rest(tau) at `n_p + tau` (n_p = |N^{kappa_p}_i| n_states H);
/// - `LinearValues`: w^i_{j_k}[f] at `k * F + f` (counts: c_i's alone).
///
/// `counts` says how many samples each mean has seen, entry by entry; its last entry counts
/// `constant`'s.
#[derive(Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineState {
    /// c_i (with `StateValues` and `ActionValues`) or b_i (with `RunningMean`).
    pub constant: f64,
    #[serde(
        default,
        skip_serializing_if = "Vec::is_empty",
        with = "crate::model::f64_bytes"
    )]
    pub values: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub counts: Vec<u64>,
}

/// (`clone_from` reuses the arrays: an agent host checkpoints every agent each iteration.)
impl Clone for BaselineState {
    fn clone(&self) -> Self {
        let mut c = BaselineState::default();
        c.clone_from(self);
        c
    }

    fn clone_from(&mut self, source: &Self) {
        let BaselineState {
            constant,
            values,
            counts,
        } = self;
        *constant = source.constant;
        values.clone_from(&source.values);
        counts.clone_from(&source.counts);
    }
}

/// What agent i's baseline is shaped by: |N^{kappa_p}_i|, |S|, |A|, gamma, N and the
/// feature map of the policies.
#[derive(Clone, Debug)]
pub struct Shape {
    pub policy_scope: usize,
    pub n_states: usize,
    pub n_actions: usize,
    pub gamma: f64,
    pub n_agents: usize,
    pub features: FeatureMap,
}

impl Shape {
    /// H of `RewardProfiles`: the least H with P(T2 >= H) = gamma^{H/2} <= 0.01.
    pub fn profile_horizon(&self) -> usize {
        (2.0 * 0.01f64.ln() / self.gamma.ln()).ceil().max(1.0) as usize
    }

    fn sizes(&self, kind: QBaseline) -> (usize, usize) {
        let cells = self.policy_scope * self.n_states;
        let v = match kind {
            QBaseline::None | QBaseline::RunningMean { .. } => return (0, 0),
            QBaseline::StateValues { .. } => cells,
            QBaseline::ActionValues { .. } => cells * (1 + self.n_actions),
            QBaseline::RewardProfiles { .. } => (cells + 1) * self.profile_horizon(),
            QBaseline::LinearValues { .. } => {
                return (self.policy_scope * self.features.n_features(), 1)
            }
        };
        (v, v + 1)
    }
}

/// Agent i's baseline: what it needs to compute b_i and to learn from a sample.
#[derive(Clone, Debug)]
pub struct Baseline {
    kind: QBaseline,
    shape: Shape,
    horizon: usize,
    state: BaselineState,
}

impl Baseline {
    /// A fresh agent's: every mean 0, no samples seen.
    pub fn new(kind: QBaseline, shape: Shape) -> Baseline {
        let (nv, nc) = shape.sizes(kind);
        Baseline {
            kind,
            horizon: shape.profile_horizon(),
            shape,
            state: BaselineState {
                constant: 0.0,
                values: vec![0.0; nv],
                counts: vec![0; nc],
            },
        }
    }

    /// The rows phi_j(s) of this iteration, with a model that answers feature vectors (the
    /// map of its shape is `FeatureMap::Observed`, which has none of its own).
    pub fn set_episode_features(&mut self, rows: FeatureMap) {
        debug_assert_eq!(rows.n_features(), self.shape.features.n_features());
        self.shape.features = rows;
    }

    /// A restored one; a state that does not fit the scenario is refused, naming the field
    /// `at`.
    pub fn restore(
        kind: QBaseline,
        shape: Shape,
        state: BaselineState,
        at: &str,
    ) -> Result<Baseline, String> {
        let (nv, nc) = shape.sizes(kind);
        if state.values.len() != nv || state.counts.len() != nc {
            return Err(format!(
                "field `{at}`: expected {nv} values and {nc} counts for q_baseline {kind:?}, got {} and {}",
                state.values.len(),
                state.counts.len()
            ));
        }
        if !state.constant.is_finite() || state.values.iter().any(|v| !v.is_finite()) {
            return Err(format!("field `{at}`: a value is not finite"));
        }
        Ok(Baseline {
            kind,
            horizon: shape.profile_horizon(),
            shape,
            state,
        })
    }

    pub fn durable(&self) -> &BaselineState {
        &self.state
    }

    /// b_i for this sample, fixed before it: a function of the states at T1 and of T2 (and,
    /// with `ActionValues`, term j's of the actions at T1 other than a_j). `snapshot` lists
    /// (j, s_{j,T1}, a_{j,T1}) for N^{kappa_p}_i in order; `steps` = T2 + 1.
    pub fn value(&self, snapshot: &[(usize, usize, usize)], steps: usize) -> Subtract {
        let st = &self.state;
        let ns = self.shape.n_states;
        let v = |k: usize, s: usize| st.values[k * ns + s];
        match self.kind {
            QBaseline::None => Subtract::Same(0.0),
            QBaseline::RunningMean { .. } => Subtract::Same(st.constant),
            QBaseline::StateValues { .. } => Subtract::Same(
                snapshot
                    .iter()
                    .enumerate()
                    .fold(st.constant, |b, (k, &(_, s, _))| b + v(k, s)),
            ),
            QBaseline::ActionValues { .. } => {
                let q: Vec<f64> = snapshot
                    .iter()
                    .enumerate()
                    .map(|(k, &(_, s, a))| st.values[self.action_value_at(snapshot.len(), k, s, a)])
                    .collect();
                let all: f64 = q.iter().sum();
                Subtract::PerTerm(
                    snapshot
                        .iter()
                        .enumerate()
                        .map(|(k, &(_, s, _))| st.constant + v(k, s) + (all - q[k]))
                        .collect(),
                )
            }
            QBaseline::LinearValues { .. } => Subtract::Same(
                snapshot
                    .iter()
                    .enumerate()
                    .fold(st.constant, |b, (k, &(j, s, _))| {
                        b + self.linear_value(k, j, s)
                    }),
            ),
            QBaseline::RewardProfiles { .. } => {
                let discount = self.shape.gamma.sqrt();
                let (h, rest) = (self.horizon, snapshot.len() * ns * self.horizon);
                let (mut b, mut weight) = (0.0, 1.0);
                for tau in 0..steps {
                    let t = tau.min(h - 1);
                    let mut step = st.values[rest + t];
                    for (k, &(_, s, _)) in snapshot.iter().enumerate() {
                        step += st.values[(k * ns + s) * h + t];
                    }
                    b += weight * step;
                    weight *= discount;
                }
                Subtract::Same(b / self.shape.n_agents as f64)
            }
        }
    }

    /// w^i_{j_k} . phi_j(s).
    fn linear_value(&self, k: usize, j: usize, s: usize) -> f64 {
        let f = self.shape.features.n_features();
        let w = &self.state.values[k * f..(k + 1) * f];
        match self.shape.features.row(j, s) {
            Some(phi) => w.iter().zip(phi).map(|(w, x)| w * x).sum(),
            None => w[s],
        }
    }

    /// Normalised LMS: w^i_{j_k} += rate (y - w . phi) phi / |phi|^2.
    fn learn_linear(&mut self, k: usize, j: usize, s: usize, y: f64, rate: f64) {
        let f = self.shape.features.n_features();
        let e = y - self.linear_value(k, j, s);
        let w = &mut self.state.values[k * f..(k + 1) * f];
        match self.shape.features.row(j, s) {
            Some(phi) => {
                let norm: f64 = phi.iter().map(|x| x * x).sum();
                if norm > 0.0 {
                    for (w, x) in w.iter_mut().zip(phi) {
                        *w += rate * e * x / norm;
                    }
                }
            }
            None => w[s] += rate * e,
        }
    }

    fn action_value_at(&self, scope: usize, k: usize, s: usize, a: usize) -> usize {
        let ns = self.shape.n_states;
        scope * ns + (k * ns + s) * self.shape.n_actions + a
    }

    /// b_i for this sample (`value`), then learn from the sample. `q` is Q-hat_i (eq. 16);
    /// `rewards[k]` the rewards r_{j,T1..=T1+T2} of the k-th agent j of
    /// N^{kappa_p+kappa_r}_i = `reward_scope`; each agent's share of Q-hat_i is made from
    /// them the same way (eq. 16 over r_j alone).
    pub fn take(
        &mut self,
        q: f64,
        snapshot: &[(usize, usize, usize)],
        reward_scope: &[usize],
        rewards: &[&[f64]],
    ) -> Subtract {
        let steps = rewards.first().map_or(0, |r| r.len());
        let b = self.value(snapshot, steps);
        self.learn(q, snapshot, reward_scope, rewards);
        b
    }

    /// Beyond the paper (`every_step`): b_{i,tau} for every tau = 0..=T1 of this sample, all
    /// fixed before it (`value` at the snapshot of each tau), then the means learn from each
    /// tau as from one sample of `take`. Learning between two taus would let b_{i,tau} read
    /// rewards that depend on a_{j,tau}, which would bias the estimate. `q[tau]` is
    /// Q-hat_{i,tau}, `snapshots[tau]` the snapshot at tau, `rewards[k]` r_{j_k, 0..=T1+T2}.
    pub fn take_every_step(
        &mut self,
        q: &[f64],
        snapshots: &[Vec<(usize, usize, usize)>],
        reward_scope: &[usize],
        rewards: &[&[f64]],
        t2: u64,
    ) -> Vec<Subtract> {
        let len = t2 as usize + 1;
        self.take_each(q, snapshots, reward_scope, len, |tau, slices| {
            slices.extend(rewards.iter().map(|r| &r[tau..tau + len]));
        })
    }

    /// `take_every_step` with a critic (`learn::critic`): Q-hat^lambda_{i,tau} is made of
    /// the lambda-return terms `terms[tau]` (x_{j_k,tau,m} at `k * (T2 + 1) + m`), and the
    /// means learn from them as from rewards. Still fixed before the sample, so unbiased.
    pub fn take_every_step_terms(
        &mut self,
        q: &[f64],
        snapshots: &[Vec<(usize, usize, usize)>],
        reward_scope: &[usize],
        terms: &[Vec<f64>],
        t2: u64,
    ) -> Vec<Subtract> {
        let len = t2 as usize + 1;
        self.take_each(q, snapshots, reward_scope, len, |tau, slices| {
            slices.extend(terms[tau].chunks(len));
        })
    }

    /// b_{i,tau} for every tau, then learn from each tau's sequences (`fill(tau, slices)`).
    fn take_each<'a>(
        &mut self,
        q: &[f64],
        snapshots: &[Vec<(usize, usize, usize)>],
        reward_scope: &[usize],
        len: usize,
        mut fill: impl FnMut(usize, &mut Vec<&'a [f64]>),
    ) -> Vec<Subtract> {
        let b = snapshots.iter().map(|s| self.value(s, len)).collect();
        let mut slices: Vec<&[f64]> = Vec::with_capacity(reward_scope.len());
        for (tau, (&q, snapshot)) in q.iter().zip(snapshots).enumerate() {
            slices.clear();
            fill(tau, &mut slices);
            self.learn(q, snapshot, reward_scope, &slices);
        }
        b
    }

    /// The means learn from one sample (see `take`).
    fn learn(
        &mut self,
        q: f64,
        snapshot: &[(usize, usize, usize)],
        reward_scope: &[usize],
        rewards: &[&[f64]],
    ) {
        let steps = rewards.first().map_or(0, |r| r.len());
        let rate = match self.kind {
            QBaseline::None => return,
            QBaseline::RunningMean { rate } => {
                self.state.constant += rate * (q - self.state.constant);
                return;
            }
            QBaseline::StateValues { rate }
            | QBaseline::ActionValues { rate }
            | QBaseline::RewardProfiles { rate }
            | QBaseline::LinearValues { rate } => rate,
        };
        let linear = matches!(self.kind, QBaseline::LinearValues { .. });
        let (ns, h) = (self.shape.n_states, self.horizon);
        let profiles = matches!(self.kind, QBaseline::RewardProfiles { .. });
        let discount = self.shape.gamma.sqrt();
        // N^{kappa_p}_i is a sub-list of N^{kappa_p+kappa_r}_i, both sorted.
        let mut k = 0;
        let mut rest = 0.0;
        let mut rest_rewards = vec![0.0; if profiles { steps } else { 0 }];
        for (&j, r) in reward_scope.iter().zip(rewards) {
            let in_scope = snapshot.get(k).filter(|e| e.0 == j).copied();
            match (in_scope, profiles) {
                (Some((_, s, _)), true) => {
                    for (tau, &x) in r.iter().enumerate() {
                        self.learn_at((k * ns + s) * h + tau.min(h - 1), x, rate);
                    }
                }
                (None, true) => {
                    for (acc, &x) in rest_rewards.iter_mut().zip(r.iter()) {
                        *acc += x;
                    }
                }
                (Some((_, s, _)), false) if linear => {
                    let share = q_hat(&[r], discount, self.shape.n_agents);
                    self.learn_linear(k, j, s, share, rate);
                }
                (Some((_, s, a)), false) => {
                    let share = q_hat(&[r], discount, self.shape.n_agents);
                    self.learn_at(k * ns + s, share, rate);
                    if matches!(self.kind, QBaseline::ActionValues { .. }) {
                        self.learn_at(self.action_value_at(snapshot.len(), k, s, a), share, rate);
                    }
                }
                (None, false) => rest += q_hat(&[r], discount, self.shape.n_agents),
            }
            k += in_scope.is_some() as usize;
        }
        if profiles {
            let at = snapshot.len() * ns * h;
            for (tau, &x) in rest_rewards.iter().enumerate() {
                self.learn_at(at + tau.min(h - 1), x, rate);
            }
        } else {
            let st = &mut self.state;
            let last = st.counts.len() - 1;
            let step = mean_step(&mut st.counts[last], rate);
            st.constant += step * (rest - st.constant);
        }
    }

    fn learn_at(&mut self, at: usize, x: f64, rate: f64) {
        let st = &mut self.state;
        let step = mean_step(&mut st.counts[at], rate);
        st.values[at] += step * (x - st.values[at]);
    }
}

/// The weight of the n-th sample: 1/n (the sample mean) until 1/n falls below `rate`.
fn mean_step(count: &mut u64, rate: f64) -> f64 {
    *count += 1;
    (1.0 / *count as f64).max(rate)
}
