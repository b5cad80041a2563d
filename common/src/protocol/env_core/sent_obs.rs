//! What the environment sent in one episode (`SentObs`): the record that answers a resend and
//! fills the checkpoint, and the one definition of an observation made from it.

use super::EnvOutput;
use crate::learn::estimator::Horizons;
use crate::protocol::wire::Observation;
use std::sync::Arc;

/// The observations of one episode, kept to answer `Resend` as columns (the states of every
/// step and the rewards of every step but the first, N values each) rather than as N x steps
/// `Observation` values: a quarter of the memory, which matters with 10,000 agents.
#[derive(Default)]
pub(super) struct SentObs {
    pub(super) t: u64,
    pub(super) horizons: Option<Horizons>,
    pub(super) n: usize,
    /// states[k * n + i] = s_{i,k}, for the steps k sent so far.
    pub(super) states: Vec<usize>,
    /// rewards[(k - 1) * n + i] = r_{i,k-1}, for the steps k >= 1 sent so far.
    pub(super) rewards: Vec<f64>,
    /// F of a model that answers feature vectors (0 otherwise), and features[(k * n + i) * F
    /// ..][..F] = phi_i(s_{i,k}).
    pub(super) f: usize,
    pub(super) features: Vec<f64>,
    /// The members of the episode's epoch (the columns of the other ids are placeholders).
    pub(super) members: Vec<usize>,
}

impl SentObs {
    pub(super) fn clear(
        &mut self,
        t: u64,
        horizons: Horizons,
        (n, members): (usize, &[usize]),
        f: usize,
    ) {
        self.t = t;
        self.members.clear();
        self.members.extend_from_slice(members);
        self.horizons = Some(horizons);
        self.n = n;
        self.f = f;
        self.states.clear();
        self.rewards.clear();
        self.features.clear();
    }

    /// The observation of step k for agent i (the one definition of what is sent).
    pub(super) fn get(&self, k: usize, i: usize) -> Observation {
        let h = self.horizons.expect("an episode");
        let reward = (k > 0).then(|| self.rewards[(k - 1) * self.n + i]);
        let mut o = obs(self.t, k as u64, self.states[k * self.n + i], reward, h);
        o.done = k as u64 == h.steps();
        if self.f > 0 {
            let at = (k * self.n + i) * self.f;
            o.features = Arc::from(&self.features[at..at + self.f]);
        }
        o
    }

    /// Records step k's states (and rewards, for k >= 1; and the vectors phi_i(s_{i,k}) of a
    /// model that answers them) and sends every member its observation (ids that are not
    /// members of the epoch get none).
    pub(super) fn send_step(
        &mut self,
        states: &[usize],
        rewards: Option<&[f64]>,
        features: &[Vec<f64>],
        members: &[usize],
        out: &mut Vec<EnvOutput>,
    ) {
        let k = self.states.len() / self.n.max(1);
        self.states.extend_from_slice(states);
        for phi in features {
            self.features.extend_from_slice(phi);
        }
        if let Some(r) = rewards {
            self.rewards.extend_from_slice(r);
        }
        for &i in members {
            out.push(EnvOutput::Observe {
                to: i,
                obs: self.get(k, i),
            });
        }
    }

    /// What was sent to agent `to` in this episode from step `from` on, in step order.
    pub(super) fn resend(&self, to: usize, from: u64, out: &mut Vec<EnvOutput>) {
        if self.horizons.is_none() || to >= self.n {
            return;
        }
        for k in from as usize..self.states.len() / self.n {
            out.push(EnvOutput::Observe {
                to,
                obs: self.get(k, to),
            });
        }
    }
}

fn obs(t: u64, step: u64, state: usize, reward: Option<f64>, h: Horizons) -> Observation {
    Observation {
        iteration: t,
        step,
        state,
        reward,
        t1: h.t1,
        t2: h.t2,
        done: false,
        features: Arc::default(),
    }
}
