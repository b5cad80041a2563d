//! Baselines b_i subtracted from Q-hat in eq. (18) (beyond the paper; absent = the paper's
//! estimator). Why it stays unbiased: b_i is fixed before the sample and depends at most on the
//! states s_{T1}, never on the actions a_{T1}, and E[grad log pi_j(a_j | s) | s] = 0 for every
//! j, so E[b_i g-hat_i] = 0. Its only effect is the spread: Q-hat on path planning is a large
//! number of one sign whose size depends mostly on where the agents are at T1.

use crate::estimator::q_hat;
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
}

impl QBaseline {
    pub fn rate(&self) -> Option<f64> {
        match *self {
            QBaseline::None => None,
            QBaseline::RunningMean { rate } | QBaseline::StateValues { rate } => Some(rate),
        }
    }
}

/// The durable part of agent i's baseline (kept in its checkpoint).
/// `values[k * n_states + s]` is V^i_{j_k}(s) for the k-th agent j_k of N^{kappa_p}_i;
/// `counts` how many samples each mean has seen (the last entry counts `constant`'s).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineState {
    /// c_i (with `StateValues`) or b_i (with `RunningMean`).
    pub constant: f64,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub values: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub counts: Vec<u64>,
}

/// Agent i's baseline: what it needs to compute b_i and to learn from a sample.
#[derive(Clone, Debug)]
pub struct Baseline {
    kind: QBaseline,
    n_states: usize,
    state: BaselineState,
}

impl Baseline {
    /// A fresh agent's: every mean 0, no samples seen. `policy_scope` = |N^{kappa_p}_i|.
    pub fn new(kind: QBaseline, policy_scope: usize, n_states: usize) -> Baseline {
        let (nv, nc) = Baseline::sizes(kind, policy_scope, n_states);
        Baseline {
            kind,
            n_states,
            state: BaselineState {
                constant: 0.0,
                values: vec![0.0; nv],
                counts: vec![0; nc],
            },
        }
    }

    /// A restored one; a state that does not fit the scenario is refused, naming the field
    /// `at`.
    pub fn restore(
        kind: QBaseline,
        policy_scope: usize,
        n_states: usize,
        state: BaselineState,
        at: &str,
    ) -> Result<Baseline, String> {
        let (nv, nc) = Baseline::sizes(kind, policy_scope, n_states);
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
            n_states,
            state,
        })
    }

    fn sizes(kind: QBaseline, policy_scope: usize, n_states: usize) -> (usize, usize) {
        match kind {
            QBaseline::StateValues { .. } => (policy_scope * n_states, policy_scope * n_states + 1),
            _ => (0, 0),
        }
    }

    pub fn durable(&self) -> &BaselineState {
        &self.state
    }

    /// b_i for this sample, fixed before it: a function of the states at T1 only.
    /// `snapshot` lists (j, s_{j,T1}, a_{j,T1}) for N^{kappa_p}_i in order; the actions are
    /// not read.
    pub fn value(&self, snapshot: &[(usize, usize, usize)]) -> f64 {
        let st = &self.state;
        match self.kind {
            QBaseline::None => 0.0,
            QBaseline::RunningMean { .. } => st.constant,
            QBaseline::StateValues { .. } => snapshot
                .iter()
                .enumerate()
                .fold(st.constant, |b, (k, &(_, s, _))| {
                    b + st.values[k * self.n_states + s]
                }),
        }
    }

    /// b_i for this sample (`value`), then learn from the sample. `q` is Q-hat_i (eq. 16);
    /// `rewards[k]` the rewards since T1 of the k-th agent of N^{kappa_p+kappa_r}_i =
    /// `reward_scope`, from which each agent's share of Q-hat_i is made the same way.
    pub fn take(
        &mut self,
        q: f64,
        snapshot: &[(usize, usize, usize)],
        reward_scope: &[usize],
        rewards: &[&[f64]],
        discount: f64,
        n_agents: usize,
    ) -> f64 {
        let b = self.value(snapshot);
        let st = &mut self.state;
        match self.kind {
            QBaseline::None => {}
            QBaseline::RunningMean { rate } => st.constant += rate * (q - st.constant),
            QBaseline::StateValues { rate } => {
                // N^{kappa_p}_i is a sub-list of N^{kappa_p+kappa_r}_i, both sorted.
                let mut k = 0;
                let mut rest = 0.0;
                for (&j, r) in reward_scope.iter().zip(rewards) {
                    let share = q_hat(&[r], discount, n_agents);
                    match snapshot.get(k) {
                        Some(&(jk, s, _)) if jk == j => {
                            let at = k * self.n_states + s;
                            let step = mean_step(&mut st.counts[at], rate);
                            st.values[at] += step * (share - st.values[at]);
                            k += 1;
                        }
                        _ => rest += share,
                    }
                }
                let last = st.counts.len() - 1;
                let step = mean_step(&mut st.counts[last], rate);
                st.constant += step * (rest - st.constant);
            }
        }
        b
    }
}

/// The weight of the n-th sample: 1/n (the sample mean) until 1/n falls below `rate`.
fn mean_step(count: &mut u64, rate: f64) -> f64 {
    *count += 1;
    (1.0 / *count as f64).max(rate)
}
