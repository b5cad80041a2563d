//! Wireless power control (paper Remark 1, scenarios.md section 4).
//!
//! Agent i is a link with power level s_i = p_i in {0, ..., p_max}; actions
//! {0, 1, 2} = {keep, -1, +1}, clipped to [0, p_max]. Reward on the current state:
//! r_i = ln(1 + p_i g_ii / (sum_{j in N^kr_i, j != i} p_j g_ij + sigma_i)) - u_i p_i.

use super::{FactoredEnv, LocalPair, RewardForm};
use crate::model::features::FeatureMap;
use crate::model::graph::Graph;
use crate::model::rng::{stream, Who};
use rand::Rng;

pub const N_ACTIONS: usize = 3;

#[derive(Clone, Debug, PartialEq)]
pub struct PowerControlParams {
    pub p_max: usize,
    /// g_ii (the same for every link).
    pub direct_gain: f64,
    /// Cross gains g_ij ~ U[low, high], drawn from the stream keyed by `gain_seed`.
    pub cross_gain_low: f64,
    pub cross_gain_high: f64,
    pub gain_seed: u64,
    pub sigma: f64,
    pub u: f64,
    pub initial_power: usize,
}

pub struct PowerControl {
    p: PowerControlParams,
    n: usize,
    scope: Vec<Vec<usize>>,
    /// gains[i][k] = g_{i, scope[i][k]} (g_ii at i's own position).
    gains: Vec<Vec<f64>>,
    initial: [(usize, f64); 1],
    transitions: Vec<[(usize, f64); 1]>,
}

/// g_ij: g_ii, or a cross gain ~ U[low, high] from the stream keyed by `gain_seed` and the
/// ordered pair (i, j), so that a pair's gain does not depend on the graph (an edge change
/// or a new link under membership changes leaves every other gain as it was).
fn pair_gain(p: &PowerControlParams, i: usize, j: usize) -> f64 {
    if i == j {
        return p.direct_gain;
    }
    let pair = ((i as u64) << 32) | j as u64;
    let u: f64 = stream(p.gain_seed, Who::EnvParams, pair).random();
    p.cross_gain_low + (p.cross_gain_high - p.cross_gain_low) * u
}

impl PowerControl {
    pub fn new(p: PowerControlParams, graph: &Graph, kappa_r: u32) -> PowerControl {
        let n = graph.n();
        let scope: Vec<Vec<usize>> = (0..n).map(|i| graph.k_hop(i, kappa_r)).collect();
        let gains = scope
            .iter()
            .enumerate()
            .map(|(i, sc)| sc.iter().map(|&j| pair_gain(&p, i, j)).collect())
            .collect();
        let n_states = p.p_max + 1;
        let transitions = (0..n_states * N_ACTIONS)
            .map(|k| {
                let (s, a) = (k / N_ACTIONS, k % N_ACTIONS);
                let next = match a {
                    1 => s.saturating_sub(1),
                    2 => (s + 1).min(p.p_max),
                    _ => s,
                };
                [(next, 1.0)]
            })
            .collect();
        PowerControl {
            initial: [(p.initial_power, 1.0)],
            p,
            n,
            scope,
            gains,
            transitions,
        }
    }

    pub fn params(&self) -> &PowerControlParams {
        &self.p
    }

    /// g_ij for j in N^kr_i (None outside the scope).
    pub fn gain(&self, i: usize, j: usize) -> Option<f64> {
        self.scope[i]
            .iter()
            .position(|&k| k == j)
            .map(|k| self.gains[i][k])
    }
}

impl FactoredEnv for PowerControl {
    fn name(&self) -> &'static str {
        "power_control"
    }
    fn n_agents(&self) -> usize {
        self.n
    }
    fn n_states(&self) -> usize {
        self.p.p_max + 1
    }
    fn n_actions(&self) -> usize {
        N_ACTIONS
    }
    fn initial(&self, _i: usize) -> &[(usize, f64)] {
        &self.initial
    }
    fn transition(&self, _i: usize, s: usize, a: usize) -> &[(usize, f64)] {
        &self.transitions[s * N_ACTIONS + a]
    }
    fn reward_scope(&self, i: usize) -> &[usize] {
        &self.scope[i]
    }
    fn reward_form(&self) -> RewardForm {
        RewardForm::StatesOnly
    }
    fn reward(&self, i: usize, local: &[LocalPair]) -> f64 {
        let mut interference = self.p.sigma;
        let mut signal = 0.0;
        for (k, &j) in self.scope[i].iter().enumerate() {
            let power = local[k].0 as f64;
            if j == i {
                signal = power * self.gains[i][k];
            } else {
                interference += power * self.gains[i][k];
            }
        }
        let own = local[self.scope[i]
            .iter()
            .position(|&j| j == i)
            .expect("scope has i")]
        .0 as f64;
        (1.0 + signal / interference).ln() - self.p.u * own
    }
    fn reward_bound(&self) -> f64 {
        let pm = self.p.p_max as f64;
        (1.0 + pm * self.p.direct_gain / self.p.sigma).ln() + self.p.u * pm
    }
    fn feature_names(&self) -> Vec<(&'static str, &'static str)> {
        vec![("linear", "(1, p / p_max): F = 2")]
    }
    /// `linear`: (1, p / p_max), a logit per action that is affine in the power level (one
    /// preference at low power, another at high, in between interpolated).
    fn named_features(&self, name: &str) -> Option<FeatureMap> {
        let pm = self.p.p_max as f64;
        (name == "linear")
            .then(|| FeatureMap::shared(self.n, self.p.p_max + 1, 2, |p| vec![1.0, p as f64 / pm]))
    }
}
