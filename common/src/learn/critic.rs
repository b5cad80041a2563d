//! A learned critic and lambda-returns (beyond the paper; opt-in by the scenario field
//! `critic`, with the every-step estimator). docs/CRITIC.md says what is biased and why.
//!
//! Agent l holds q_l(s_l, a_l), an estimate of E[sum_k gamma^k r_{l,tau+k} | s_{l,tau},
//! a_{l,tau}]: a table over its own (state, action) with the one-hot map, linear in the
//! policy's features otherwise (q_l = w_{l,a} . phi_l(s)). During the rollout it records
//! c_{l,t} = q_l(s_{l,t}, a_{l,t}) for every step and relays them beside its rewards, so
//! that agent i can form, for every tau <= T1,
//!
//! Q-hat^lambda_{i,tau} = (1/N) sum_{l in N^{kappa_p+kappa_r}_i} y^lambda_{l,tau},
//! y^lambda_{l,tau} = sum_{k=0}^{T2} gamma^{k/2} x_{l,tau,k},
//! x_{l,tau,k} = lambda^k r_{l,tau+k} + [k >= 1] lambda^{k-1} (1 - lambda) c_{l,tau+k}.
//!
//! Why this is the lambda-return: T2 is drawn independently with P(T2 >= k) = gamma^{k/2},
//! so E_{T2}[y^lambda_{l,tau}] = sum_k (gamma lambda)^k r_{l,tau+k} plus
//! sum_{m >= 1} gamma^m lambda^{m-1} (1 - lambda) c_{l,tau+m}, the forward-view
//! lambda-return G^lambda of the episode's continuation (Sutton and Barto, ch. 12; with an
//! action-value critic, SARSA(lambda)'s). At lambda = 1 it is eq. (16)'s Q-hat exactly (the
//! unbiased estimator; `lambda_q_hats` then calls `q_hats`, bit for bit); at lambda = 0 it
//! is r_{l,tau} + [T2 >= 1] gamma^{1/2} c_{l,tau+1}, whose mean is the TD(0) target
//! r + gamma q_l(s', a'). Only steps 0..=T1+T2 of the episode are read: nothing new is sampled.
//!
//! Learning (forward-view TD(lambda), semi-gradient): after the iteration, agent l moves
//! q_l(s_{l,tau}, a_{l,tau}) towards y^lambda_{l,tau} for tau = 0..=T1, with every value of
//! the episode computed by the critic as it was before (so no term reads its own update).

use crate::learn::estimator::{
    every_step_gradient, q_hat, q_hats, EstimatorLaw, Horizons, Sampler, Subtract,
};
use crate::model::features::FeatureMap;
use crate::model::params::Params;
use crate::model::rng::Stream;
use serde::{Deserialize, Serialize};

/// The scenario field `critic`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticSpec {
    /// lambda in [0, 1]: 1 = the Monte Carlo Q-hat (unbiased), 0 = one reward and the critic.
    pub lambda: f64,
    /// The critic's step: a table cell averages its first 1/rate targets, then moves at
    /// `rate`; linear weights move by normalised LMS at `rate`.
    pub rate: f64,
}

impl CriticSpec {
    /// A field that is out of range, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        if !(0.0..=1.0).contains(&self.lambda) {
            return Some((
                "critic.lambda",
                format!("must be in [0, 1], got {}", self.lambda),
            ));
        }
        if !(self.rate > 0.0 && self.rate <= 1.0) {
            return Some((
                "critic.rate",
                format!("must be in (0, 1], got {}", self.rate),
            ));
        }
        None
    }

    /// Does Q-hat use the critic at all (lambda < 1)?
    pub fn bootstraps(&self) -> bool {
        self.lambda < 1.0
    }
}

/// The durable part of q_l (kept in agent l's checkpoint): with the one-hot map
/// `values[s * |A| + a]` and a count per cell; with features `values[a * F + f]` = w_{l,a}[f]
/// and no counts.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticState {
    #[serde(with = "crate::model::f64_bytes")]
    pub values: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub counts: Vec<u64>,
}

/// Agent l's critic q_l.
#[derive(Clone, Debug)]
pub struct Critic {
    spec: CriticSpec,
    id: usize,
    features: FeatureMap,
    n_actions: usize,
    state: CriticState,
}

impl Critic {
    /// A fresh critic: q_l = 0 everywhere.
    pub fn new(spec: CriticSpec, id: usize, features: FeatureMap, n_actions: usize) -> Critic {
        let (nv, nc) = Critic::sizes(&features, n_actions);
        Critic {
            spec,
            id,
            features,
            n_actions,
            state: CriticState {
                values: vec![0.0; nv],
                counts: vec![0; nc],
            },
        }
    }

    fn sizes(features: &FeatureMap, n_actions: usize) -> (usize, usize) {
        match features.is_one_hot() {
            true => {
                let cells = features.n_states() * n_actions;
                (cells, cells)
            }
            false => (features.n_features() * n_actions, 0),
        }
    }

    /// A restored one; a state that does not fit is refused, naming the field `at`.
    pub fn restore(
        spec: CriticSpec,
        id: usize,
        features: FeatureMap,
        n_actions: usize,
        state: CriticState,
        at: &str,
    ) -> Result<Critic, String> {
        let (nv, nc) = Critic::sizes(&features, n_actions);
        if state.values.len() != nv || state.counts.len() != nc {
            return Err(format!(
                "field `{at}`: expected {nv} values and {nc} counts for the critic, got {} and {}",
                state.values.len(),
                state.counts.len()
            ));
        }
        if state.values.iter().any(|v| !v.is_finite()) {
            return Err(format!("field `{at}`: a value is not finite"));
        }
        Ok(Critic {
            spec,
            id,
            features,
            n_actions,
            state,
        })
    }

    pub fn spec(&self) -> CriticSpec {
        self.spec
    }

    pub fn durable(&self) -> &CriticState {
        &self.state
    }

    /// q_l(s, a). `phi` is phi_l(s) when the model answers feature vectors (the map has no
    /// rows of its own); otherwise the map's row of s is used.
    pub fn value(&self, s: usize, phi: Option<&[f64]>, a: usize) -> f64 {
        match self.row(s, phi) {
            None => self.state.values[s * self.n_actions + a],
            Some(phi) => dot(self.weights(a), phi),
        }
    }

    fn row<'a>(&'a self, s: usize, phi: Option<&'a [f64]>) -> Option<&'a [f64]> {
        if self.features.is_one_hot() {
            return None;
        }
        Some(phi.unwrap_or_else(|| {
            self.features
                .row(self.id, s)
                .expect("a matrix map has rows")
        }))
    }

    fn weights(&self, a: usize) -> &[f64] {
        let f = self.features.n_features();
        &self.state.values[a * f..(a + 1) * f]
    }

    /// Moves q_l(s, a) towards the target y (see the module's "Learning").
    pub fn learn(&mut self, s: usize, phi: Option<&[f64]>, a: usize, y: f64) {
        let rate = self.spec.rate;
        let e = y - self.value(s, phi, a);
        match self.row(s, phi).map(<[f64]>::to_vec) {
            None => {
                let at = s * self.n_actions + a;
                let count = &mut self.state.counts[at];
                *count += 1;
                let step = (1.0 / *count as f64).max(rate);
                self.state.values[at] += step * e;
            }
            Some(phi) => {
                let norm: f64 = phi.iter().map(|x| x * x).sum();
                if norm > 0.0 {
                    let f = self.features.n_features();
                    let w = &mut self.state.values[a * f..(a + 1) * f];
                    for (w, x) in w.iter_mut().zip(&phi) {
                        *w += rate * e * x / norm;
                    }
                }
            }
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// x_{l,tau,k} for k = 0..len (module doc), from agent l's rewards r_{l,0..} and critic
/// values c_{l,0..} (same length), into `out`.
pub fn lambda_terms(
    rewards: &[f64],
    values: &[f64],
    tau: usize,
    len: usize,
    lambda: f64,
    out: &mut Vec<f64>,
) {
    out.clear();
    // lambda^k, and lambda^{k-1} (0^0 = 1: at lambda = 0 the one bootstrap term is k = 1).
    let (mut lk, mut before) = (1.0, 0.0);
    for k in 0..len {
        let mut x = lk * rewards[tau + k];
        if k >= 1 {
            x += before * (1.0 - lambda) * values[tau + k];
        }
        out.push(x);
        before = lk;
        lk *= lambda;
    }
}

/// Q-hat^lambda_{i,tau} for tau = 0..=T1, and the terms it was made of:
/// `terms[tau][k * (T2 + 1) + m]` is x_{j_k,tau,m} for the k-th agent of the scope.
/// `rewards[k]` and `values[k]` are r and c of the k-th agent of N^{kappa_p+kappa_r}_i over
/// 0..=T1+T2. With lambda = 1 the Q-hats are `q_hats`' (bit for bit) and the terms the rewards.
pub fn lambda_q_hats(
    rewards: &[&[f64]],
    values: &[&[f64]],
    h: Horizons,
    discount: f64,
    n_agents: usize,
    lambda: f64,
) -> (Vec<f64>, Vec<Vec<f64>>) {
    let len = h.t2 as usize + 1;
    let mut terms = Vec::with_capacity(h.t1 as usize + 1);
    let mut x = Vec::with_capacity(len);
    for tau in 0..=h.t1 as usize {
        let mut row = Vec::with_capacity(rewards.len() * len);
        for (r, c) in rewards.iter().zip(values) {
            match lambda == 1.0 {
                true => row.extend_from_slice(&r[tau..tau + len]),
                false => {
                    lambda_terms(r, c, tau, len, lambda, &mut x);
                    row.extend_from_slice(&x);
                }
            }
        }
        terms.push(row);
    }
    let q = match lambda == 1.0 {
        true => q_hats(rewards, h, discount, n_agents),
        false => terms
            .iter()
            .map(|row| {
                let slices: Vec<&[f64]> = row.chunks(len).collect();
                q_hat(&slices, discount, n_agents)
            })
            .collect(),
    };
    (q, terms)
}

/// y^lambda_{l,tau} of agent l for tau = 0..=T1: its own targets (module doc, "Learning").
pub fn own_targets(
    rewards: &[f64],
    values: &[f64],
    h: Horizons,
    discount: f64,
    lambda: f64,
) -> Vec<f64> {
    let len = h.t2 as usize + 1;
    let mut x = Vec::with_capacity(len);
    (0..=h.t1 as usize)
        .map(|tau| {
            lambda_terms(rewards, values, tau, len, lambda, &mut x);
            q_hat(&[&x], discount, 1)
        })
        .collect()
}

/// b_{i,tau} of one sample for `Sampler::critic_gradients`: called with (i, Q-hat^lambda_{i,tau}
/// by tau, the snapshots of N^{kappa_p}_i by tau, N^{kappa_p+kappa_r}_i, the terms of each
/// tau, the horizons); see `Baseline::take_every_step_terms`.
pub type CriticBaseline<'a> = dyn FnMut(
        usize,
        &[f64],
        &[Vec<(usize, usize, usize)>],
        &[usize],
        &[Vec<f64>],
        Horizons,
    ) -> Vec<Subtract>
    + 'a;

impl Sampler<'_> {
    /// `every_step_gradients` with agent l's critic `critics[l]`: the values c_{l,t} of
    /// every step are taken first, Q-hat^lambda replaces Q-hat, and (when `learn`) each
    /// critic then learns from its own targets. The agent core's arithmetic.
    pub fn critic_gradients(
        &self,
        theta: &Params,
        law: EstimatorLaw,
        baseline: &mut CriticBaseline,
        critics: &mut [Critic],
        learn: bool,
        rng: &mut Stream,
    ) -> Vec<f64> {
        let ep = self.episode(theta, law, rng);
        let n = self.env.n_agents();
        let values: Vec<Vec<f64>> = (0..n)
            .map(|l| {
                (0..ep.rewards[l].len())
                    .map(|t| critics[l].value(ep.states[t][l], None, ep.actions[t][l]))
                    .collect()
            })
            .collect();
        let lambda = critics.first().map_or(1.0, |c| c.spec.lambda);
        let grads = self.per_agent(|i, reward_scope, policy_scope| {
            let r: Vec<&[f64]> = reward_scope.iter().map(|&j| &ep.rewards[j][..]).collect();
            let c: Vec<&[f64]> = reward_scope.iter().map(|&j| &values[j][..]).collect();
            let (q, terms) = lambda_q_hats(&r, &c, ep.h, law.q_discount, n, lambda);
            let snapshots: Vec<_> = (0..=ep.h.t1 as usize)
                .map(|tau| ep.snapshot(tau, policy_scope))
                .collect();
            let b = baseline(i, &q, &snapshots, reward_scope, &terms, ep.h);
            every_step_gradient(self.policy, i, &snapshots, theta, &q, &b)
        });
        if learn {
            for (l, critic) in critics.iter_mut().enumerate() {
                let y = own_targets(&ep.rewards[l], &values[l], ep.h, law.q_discount, lambda);
                for (tau, y) in y.into_iter().enumerate() {
                    critic.learn(ep.states[tau][l], None, ep.actions[tau][l], y);
                }
            }
        }
        grads
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// E_{T2}[y^lambda] over T2 ~ Geom(1 - gamma^{1/2}) equals the lambda-return of the
    /// continuation, sum_k (gamma lambda)^k r_k + sum_{m>=1} gamma^m lambda^{m-1}(1-lambda) c_m,
    /// computed here by the recursion G_k = r_k + gamma ((1 - lambda) c_{k+1} + lambda G_{k+1}).
    #[test]
    fn the_mean_over_t2_is_the_lambda_return() {
        let gamma: f64 = 0.9;
        let horizon = 400; // gamma^{400/2} < 1e-9
        let r: Vec<f64> = (0..=horizon).map(|k| ((k * 7 % 5) as f64) - 2.0).collect();
        let c: Vec<f64> = (0..=horizon).map(|k| 3.0 - ((k * 3 % 4) as f64)).collect();
        for lambda in [0.0, 0.3, 0.9, 1.0] {
            let mut g = 0.0;
            for k in (0..horizon).rev() {
                g = r[k] + gamma * ((1.0 - lambda) * c[k + 1] + lambda * g);
            }
            let q = gamma.sqrt();
            let mut mean = 0.0;
            let mut x = Vec::new();
            for t2 in 0..horizon - 1 {
                let p = (1.0 - q) * q.powi(t2 as i32);
                lambda_terms(&r, &c, 0, t2 + 1, lambda, &mut x);
                mean += p * q_hat(&[&x], q, 1);
            }
            assert!((mean - g).abs() < 1e-6, "lambda {lambda}: {mean} vs {g}");
        }
    }

    #[test]
    fn lambda_one_is_eq_16_bit_for_bit_and_lambda_zero_is_td() {
        let h = Horizons { t1: 3, t2: 4 };
        let r1: Vec<f64> = (0..8).map(|k| 0.1 * k as f64 - 0.3).collect();
        let r2: Vec<f64> = (0..8).map(|k| -0.7 + 0.05 * (k * k) as f64).collect();
        let c: Vec<f64> = (0..8).map(|k| 1.0 + k as f64).collect();
        let (rw, cv) = ([&r1[..], &r2[..]], [&c[..], &c[..]]);
        let d = 0.9f64.sqrt();
        let (q, terms) = lambda_q_hats(&rw, &cv, h, d, 5, 1.0);
        let want = q_hats(&rw, h, d, 5);
        assert!(q.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()));
        assert_eq!(terms[2], [&r1[2..7], &r2[2..7]].concat());
        let (q0, _) = lambda_q_hats(&rw, &cv, h, d, 5, 0.0);
        for tau in 0..=3 {
            let td = (r1[tau] + r2[tau] + d * 2.0 * c[tau + 1]) / 5.0;
            assert!(
                (q0[tau] - td).abs() < 1e-12,
                "tau {tau}: {} vs {td}",
                q0[tau]
            );
        }
    }

    #[test]
    fn a_table_cell_averages_then_moves_at_the_rate() {
        let spec = CriticSpec {
            lambda: 0.5,
            rate: 0.25,
        };
        let mut c = Critic::new(spec, 0, FeatureMap::one_hot(3), 2);
        for y in [1.0, 2.0, 3.0] {
            c.learn(2, None, 1, y);
        }
        assert!(
            (c.value(2, None, 1) - 2.0).abs() < 1e-12,
            "the mean of three"
        );
        c.learn(2, None, 1, 6.0);
        assert!(
            (c.value(2, None, 1) - 3.0).abs() < 1e-12,
            "then 1/4 of the way"
        );
        assert_eq!(c.value(0, None, 0), 0.0);
        let bad = CriticState {
            values: vec![0.0; 5],
            counts: vec![0; 6],
        };
        let e =
            Critic::restore(spec, 0, FeatureMap::one_hot(3), 2, bad, "core.critic").unwrap_err();
        assert!(
            e.contains("core.critic") && e.contains("expected 6 values"),
            "{e}"
        );
    }
}
