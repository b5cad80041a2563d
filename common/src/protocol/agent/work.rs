//! The buffers of the iteration in progress (recycled from one iteration to the next) and its observation window.

use super::*;

pub(super) struct Known {
    pub(super) snapshot: Option<(usize, usize)>,
    pub(super) rewards: Arc<[f64]>,
    /// Every-step estimator: (s_tau, a_tau) for tau < T1 (empty otherwise).
    pub(super) earlier: Arc<[(usize, usize)]>,
    /// With a model that answers feature vectors: phi(s) of the states of `earlier` then
    /// `snapshot`, F each (those states are their indices here); empty otherwise.
    pub(super) features: Arc<[f64]>,
    /// With a critic: c_{origin,t} for t = 0..=T1+T2 (empty otherwise).
    pub(super) values: Arc<[f64]>,
}

impl Known {
    /// (s_tau, a_tau) of this origin for tau <= T1: an earlier snapshot, or the one at T1.
    pub(super) fn visit(&self, tau: usize) -> (usize, usize) {
        match self.earlier.get(tau) {
            Some(&e) => e,
            None => self.snapshot.expect("snapshots cover N^kappa_p_i"),
        }
    }
}

/// Work of the iteration in progress. Buffers are indexed by the sender's position in the
/// sorted neighbour list (or by agent id), and recycled from one iteration to the next.
///
/// `repr(C)` keeps the declaration order: the fields every rollout step reads come first and
/// share a few cache lines. At N = 10,000 agents each env step visits every agent once, so an
/// agent's lines are cold at each step and every extra line is a miss.
#[repr(C)]
pub(super) struct Work {
    pub(super) t: u64,
    pub(super) stage: Stage,
    pub(super) next_step: u64,
    pub(super) horizons: Option<Horizons>,
    pub(super) snapshot: Option<(usize, usize)>,
    /// Every-step estimator: this agent's (s_tau, a_tau) for tau < T1.
    pub(super) earlier: Vec<(usize, usize)>,
    /// Observations not yet acted on, by step.
    pub(super) obs: ObsWindow,
    /// pi_i(. | s, theta-hat^i) for every s; with a model that answers feature vectors, the
    /// mixed parameters instead (d numbers: pi_i(. | phi) is a softmax of phi^T of them).
    pub(super) own_table: Vec<f64>,
    pub(super) rewards: Vec<f64>,
    /// With a critic: this agent's c_{i,t} = q_i(s_{i,t}, a_{i,t}), by step.
    pub(super) values: Vec<f64>,
    /// With a model that answers feature vectors: the vectors of the visits recorded so far
    /// (`earlier`, then the snapshot), and a buffer for pi_i(. | phi).
    pub(super) own_features: Vec<f64>,
    pub(super) probs: Vec<f64>,
    pub(super) rng: Stream,
    /// What this iteration sent (its own change too, once sent).
    pub(super) sent: Sent,
    /// known[k]: what this agent holds about the k-th origin of its reward scope
    /// N^{kappa_p+kappa_r}_i (sorted) after the relay rounds so far.
    pub(super) known: Vec<Option<Known>>,
    /// relays[r - 1][k]: round r from the k-th neighbour; the flag says the reward lengths
    /// were checked.
    pub(super) relays: Vec<Vec<Option<(Relay, bool)>>>,
    pub(super) relay_count: Vec<usize>,
    pub(super) deltas: Vec<Option<Arc<[f64]>>>,
    pub(super) delta_count: usize,
}

/// Observations filed but not yet acted on: slot k holds the one of step next_step + k.
/// In a clean run the env is never ahead of the agent (it sends step k + 1 after every
/// action of step k), so only slot 0 is used, and it is inline: no heap line to miss at each
/// step. Later slots (a copy arriving early after a loss) go to `later`.
#[derive(Default)]
pub(super) struct ObsWindow {
    pub(super) front: Option<Observation>,
    /// later[k]: slot k + 1.
    pub(super) later: std::collections::VecDeque<Option<Observation>>,
}

impl ObsWindow {
    pub(super) fn clear(&mut self) {
        self.front = None;
        self.later.clear();
    }

    pub(super) fn is_filled(&self, slot: usize) -> bool {
        match slot {
            0 => self.front.is_some(),
            k => self.later.get(k - 1).is_some_and(Option::is_some),
        }
    }

    pub(super) fn file(&mut self, slot: usize, o: Observation) {
        if slot == 0 {
            self.front = Some(o);
            return;
        }
        if self.later.len() < slot {
            self.later.resize(slot, None);
        }
        self.later[slot - 1] = Some(o);
    }

    /// Takes slot 0 (an invalid observation leaves it empty for a valid copy).
    pub(super) fn take_front(&mut self) -> Option<Observation> {
        self.front.take()
    }

    /// The step of slot 0 is done: every slot moves down by one.
    pub(super) fn shift(&mut self) {
        self.front = self.later.pop_front().flatten();
    }
}

impl Work {
    pub(super) fn new(scope: usize, degree: usize, rounds: u32) -> Work {
        Work {
            t: 0,
            stage: Stage::Mixing,
            own_table: Vec::new(),
            rng: rng::stream(0, Who::Env, 0),
            obs: Default::default(),
            next_step: 0,
            horizons: None,
            snapshot: None,
            earlier: Vec::new(),
            rewards: Vec::new(),
            values: Vec::new(),
            own_features: Vec::new(),
            probs: Vec::new(),
            known: (0..scope).map(|_| None).collect(),
            relays: vec![vec![None; degree]; rounds as usize],
            relay_count: vec![0; rounds as usize],
            deltas: vec![None; degree],
            delta_count: 0,
            sent: Sent::default(),
        }
    }

    /// Clears everything for iteration t, keeping the allocations.
    pub(super) fn reset(&mut self, t: u64, rng: Stream) {
        self.t = t;
        self.stage = Stage::Mixing;
        self.rng = rng;
        self.obs.clear();
        self.next_step = 0;
        self.horizons = None;
        self.snapshot = None;
        self.earlier.clear();
        self.rewards.clear();
        self.values.clear();
        self.own_features.clear();
        self.known.iter_mut().for_each(|k| *k = None);
        self.relays.iter_mut().flatten().for_each(|r| *r = None);
        self.relay_count.fill(0);
        self.deltas.iter_mut().for_each(|d| *d = None);
        self.delta_count = 0;
        self.sent.clear(t);
    }
}
