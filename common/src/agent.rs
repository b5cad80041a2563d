//! The DSCP agent core (Algorithm 1, one agent): a pure, deterministic, sans-IO state
//! machine. Inputs: `Start(t)`, observations from the environment, messages from graph
//! neighbours. Outputs: actions, messages to neighbours, and events (iteration done,
//! dropped or rejected input). No clock, no global RNG, no IO: the in-process runner and the
//! networked agent process drive this same code.
//!
//! One iteration t, in stages:
//! 1. Mixing (eq. 10): send (p_{i,t}, breve-theta^i_t) to each neighbour; with all of theirs,
//!    p_{i,t+1} = sum_l w_il p_{l,t} and theta-hat^i_{j,t} = sum_l w_il breve-theta^l_{j,t} / p_{i,t+1}
//!    (`estimates::ParamEstimates`, global or localized push-sum).
//! 2. Rollout: act a_{i,tau} ~ pi_i(. | s_{i,tau}, theta-hat^i) for tau = 0..=T1+T2; keep the
//!    snapshot (s_{i,T1}, a_{i,T1}) and the rewards r_{i,T1..=T1+T2}.
//! 3. Relay, rounds r = 1..=kappa_p + kappa_r: forward along edges what was learnt in round
//!    r - 1, so that agent i holds the snapshots of N^{kappa_p}_i and the rewards of
//!    N^{kappa_p+kappa_r}_i (Assumptions 3 and 6). Snapshots travel only in rounds <= kappa_p.
//! 4. Update: Q-hat (eq. 16), g-hat (eq. 17), theta_{i,t+1} (eq. 18-19); send the change
//!    theta_{i,t+1} - theta_{i,t} to each neighbour.
//! 5. Deltas (eq. 20): with all neighbours' changes,
//!    breve-theta^i_{j,t+1} = sum_l w_il breve-theta^l_{j,t} + [j in N_i] w_ij N (theta_{j,t+1} - theta_{j,t})
//!    (`ParamEstimates::correct`; N becomes |B_j| with the localized push-sum).
//!
//! Every sum over neighbours runs in ascending id order, so results do not depend on the
//! order in which messages arrive.

use crate::estimates::{all_finite, ParamEstimates, SentMix, Weights};
use crate::estimator::{baselined_gradient, q_hat, Horizons};
use crate::params::{HeldRows, Params};
use crate::prefetch;
use crate::q_baseline::{Baseline, BaselineState};
use crate::rng::{self, Stream, Who};
use crate::scenario::Setup;
use crate::wire::{
    Action, Delta, NeighbourBody, NeighbourMsg, Observation, Peer, Relay, Report, Want, Wanted,
};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// An input to the agent core.
#[derive(Clone, Debug, PartialEq)]
pub enum AgentInput {
    /// Begin iteration t (must be the one after the last completed).
    Start(u64),
    Observation(Observation),
    Neighbour(NeighbourMsg),
    /// `to` asks again for what this agent sent it of iteration `since` and later (loss
    /// recovery, or `to` restarted). The core answers with the messages it still holds: those
    /// of the iteration in progress and of the last completed one (kept in the checkpoint),
    /// which is all a neighbour or the env can still be waiting for (they are never two
    /// iterations behind).
    Resend {
        to: Peer,
        since: u64,
    },
    /// `to` asks for one message it misses (`Want`: a targeted resend request); answered
    /// only if this agent is one of the senders named and still holds it.
    Want {
        to: Peer,
        want: Want,
    },
}

/// Why an input was not used.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DropKind {
    /// For an iteration or stage that is already over.
    Stale,
    /// The same sender already delivered this message.
    Duplicate,
    /// Malformed, out of range, or from an agent that may not send it.
    Invalid,
}

/// An output of the agent core.
#[derive(Clone, Debug, PartialEq)]
pub enum AgentOutput {
    /// To the environment.
    Act(Action),
    /// To a graph neighbour.
    Send(NeighbourMsg),
    /// Iteration t is complete; the durable state is that of iteration t + 1.
    Done(u64),
    /// An input was dropped, with the reason (count and log it).
    Dropped { kind: DropKind, reason: String },
}

/// Misuse of the core by its driver (not bad network input).
#[derive(Clone, Debug, PartialEq)]
pub struct DriverError(pub String);

impl std::fmt::Display for DriverError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for DriverError {}

/// The durable state at an iteration boundary: all a restart needs (issue: crash and resume).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentCheckpoint {
    pub id: usize,
    pub scenario_hash: String,
    /// The last completed iteration (0 before the first).
    pub completed: u64,
    pub theta: Vec<f64>,
    /// breve-theta^i: one row per agent it estimates, in ascending id order (all N with the
    /// paper's push-sum, N^R_i with the localized one).
    pub breve: Params,
    /// p_i: a number (global push-sum) or one weight per row of `breve` (localized).
    pub p: Weights,
    /// The Q-hat baseline's learnt means (empty without one).
    #[serde(default)]
    pub q_baseline: BaselineState,
    /// What iteration `completed` sent (None before the first).
    #[serde(default)]
    pub sent: Option<SentCheckpoint>,
}

/// Everything agent i sent in iteration `completed`, kept in its checkpoint: a neighbour or
/// the env restored from an earlier checkpoint (killed together with this agent, or having
/// lost a message) may ask for any of it again, and nobody else holds it. Neighbours are
/// never more than one iteration apart, so nothing older can be asked for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SentCheckpoint {
    /// eq. (10), sending side: p_{i,t} and breve-theta^i_t at the start of the iteration, in
    /// the form of `core.p` and `core.breve`; each neighbour's push-sum message is made again
    /// from them.
    pub p: Weights,
    pub breve: Params,
    /// The relay rounds sent (every neighbour got the same).
    pub relays: Vec<Relay>,
    /// a_{i,0}, a_{i,1}, ...: the actions sent to the env, by step.
    pub actions: Vec<usize>,
    /// theta_{i,t+1} - theta_{i,t}: the change sent to the neighbours.
    pub delta: Vec<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Stage {
    Mixing,
    Rollout,
    Relay(u32),
    Deltas,
}

struct Known {
    snapshot: Option<(usize, usize)>,
    rewards: Arc<[f64]>,
}

/// Work of the iteration in progress. Buffers are indexed by the sender's position in the
/// sorted neighbour list (or by agent id), and recycled from one iteration to the next.
///
/// `repr(C)` keeps the declaration order: the fields every rollout step reads come first and
/// share a few cache lines. At N = 10,000 agents each env step visits every agent once, so an
/// agent's lines are cold at each step and every extra line is a miss.
#[repr(C)]
struct Work {
    t: u64,
    stage: Stage,
    next_step: u64,
    horizons: Option<Horizons>,
    snapshot: Option<(usize, usize)>,
    /// Observations not yet acted on, by step.
    obs: ObsWindow,
    own_table: Vec<f64>,
    rewards: Vec<f64>,
    rng: Stream,
    /// What this iteration sent (its own change too, once sent).
    sent: Sent,
    /// known[k]: what this agent holds about the k-th origin of its reward scope
    /// N^{kappa_p+kappa_r}_i (sorted) after the relay rounds so far.
    known: Vec<Option<Known>>,
    /// relays[r - 1][k]: round r from the k-th neighbour; the flag says the reward lengths
    /// were checked.
    relays: Vec<Vec<Option<(Relay, bool)>>>,
    relay_count: Vec<usize>,
    deltas: Vec<Option<Arc<[f64]>>>,
    delta_count: usize,
}

/// Observations filed but not yet acted on: slot k holds the one of step next_step + k.
/// In a clean run the env is never ahead of the agent (it sends step k + 1 after every
/// action of step k), so only slot 0 is used, and it is inline: no heap line to miss at each
/// step. Later slots (a copy arriving early after a loss) go to `later`.
#[derive(Default)]
struct ObsWindow {
    front: Option<Observation>,
    /// later[k]: slot k + 1.
    later: std::collections::VecDeque<Option<Observation>>,
}

impl ObsWindow {
    fn clear(&mut self) {
        self.front = None;
        self.later.clear();
    }

    fn is_filled(&self, slot: usize) -> bool {
        match slot {
            0 => self.front.is_some(),
            k => self.later.get(k - 1).is_some_and(Option::is_some),
        }
    }

    fn file(&mut self, slot: usize, o: Observation) {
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
    fn take_front(&mut self) -> Option<Observation> {
        self.front.take()
    }

    /// The step of slot 0 is done: every slot moves down by one.
    fn shift(&mut self) {
        self.front = self.later.pop_front().flatten();
    }
}

/// What an agent sent in one iteration, to answer `Resend`.
#[derive(Default)]
#[repr(C)]
struct Sent {
    /// a_{i,0}, a_{i,1}, ...: the actions sent, by step (first: a rollout step pushes here).
    actions: Vec<usize>,
    t: u64,
    /// What the push-sum messages were made of (set at the start); each neighbour's message
    /// is made again from it for a resend.
    mix: Option<SentMix>,
    relays: Vec<Relay>,
    /// The change, once sent.
    delta: Option<Arc<[f64]>>,
}

impl Sent {
    fn clear(&mut self, t: u64) {
        self.t = t;
        self.mix = None;
        self.relays.clear();
        self.actions.clear();
        self.delta = None;
    }

    /// What this iteration sent to neighbour `l`, the `k`-th: all of it, or the one kind
    /// `only`.
    fn resend_to_neighbour(
        &self,
        push_sum: &ParamEstimates,
        (from, l, k): (usize, usize, usize),
        only: Option<Wanted>,
        out: &mut Vec<AgentOutput>,
    ) {
        let wanted = |w: Wanted| only.is_none_or(|o| o == w);
        let mut send = |body| {
            out.push(AgentOutput::Send(NeighbourMsg {
                iteration: self.t,
                from,
                to: l,
                body,
            }))
        };
        if let Some(m) = self.mix.as_ref().filter(|_| wanted(Wanted::Mix)) {
            send(push_sum.message(m, k));
        }
        for r in &self.relays {
            if wanted(Wanted::Relay { round: r.round }) {
                send(NeighbourBody::Relay(r.clone()));
            }
        }
        if let Some(d) = self.delta.as_ref().filter(|_| wanted(Wanted::Delta)) {
            send(NeighbourBody::Delta(Delta { delta: d.clone() }));
        }
    }

    /// The actions this iteration sent to the env: all, or the one of step `only`.
    fn resend_to_env(&self, only: Option<u64>, out: &mut Vec<AgentOutput>) {
        for (step, &action) in self.actions.iter().enumerate() {
            if only.is_none_or(|s| s == step as u64) {
                out.push(AgentOutput::Act(Action {
                    iteration: self.t,
                    step: step as u64,
                    action,
                }));
            }
        }
    }
}

impl Work {
    fn new(scope: usize, degree: usize, rounds: u32) -> Work {
        Work {
            t: 0,
            stage: Stage::Mixing,
            own_table: Vec::new(),
            rng: rng::stream(0, Who::Env, 0),
            obs: Default::default(),
            next_step: 0,
            horizons: None,
            snapshot: None,
            rewards: Vec::new(),
            known: (0..scope).map(|_| None).collect(),
            relays: vec![vec![None; degree]; rounds as usize],
            relay_count: vec![0; rounds as usize],
            deltas: vec![None; degree],
            delta_count: 0,
            sent: Sent::default(),
        }
    }

    /// Clears everything for iteration t, keeping the allocations.
    fn reset(&mut self, t: u64, rng: Stream) {
        self.t = t;
        self.stage = Stage::Mixing;
        self.rng = rng;
        self.obs.clear();
        self.next_step = 0;
        self.horizons = None;
        self.snapshot = None;
        self.rewards.clear();
        self.known.iter_mut().for_each(|k| *k = None);
        self.relays.iter_mut().flatten().for_each(|r| *r = None);
        self.relay_count.fill(0);
        self.deltas.iter_mut().for_each(|d| *d = None);
        self.delta_count = 0;
        self.sent.clear(t);
    }
}

/// `repr(C)`: what `handle` reads for every input (`completed`, `work`) comes first.
#[repr(C)]
pub struct AgentCore {
    setup: Arc<Setup>,
    id: usize,
    completed: u64,
    work: Option<Work>,
    neighbours: Vec<usize>,
    /// Position of i among N_i + i (sorted).
    me: usize,
    policy_scope: Vec<usize>,
    reward_scope: Vec<usize>,
    /// origins[k][r - 1]: the origins a relay round r from the k-th neighbour must carry
    /// (those r - 1 hops from it, sorted).
    origins: Vec<Vec<Vec<usize>>>,
    theta: Vec<f64>,
    /// breve-theta^i, p_i and theta-hat^i (eq. 10, 20).
    push_sum: ParamEstimates,
    /// b_i of eq. (18) with a baseline (beyond the paper).
    baseline: Baseline,
    /// What was sent in iteration `completed` (restored from the checkpoint after a restart).
    last_sent: Option<Sent>,
    /// The buffers of the last iteration, for reuse.
    spare: Option<Work>,
    /// Inputs for the next iteration, kept until it starts.
    future: Vec<AgentInput>,
}

impl AgentCore {
    /// A fresh agent: theta_{i,1} = breve-theta^i_{j,1} = 0, p_{i,1} = 1 (Algorithm 1).
    pub fn new(setup: Arc<Setup>, id: usize) -> AgentCore {
        let s = &setup.spec;
        let push_sum = ParamEstimates::new(&setup.graph, s.estimates, s.kappa_p, id, setup.dim());
        let baseline = Baseline::new(s.q_baseline, setup.baseline_shape(id));
        AgentCore::assemble(
            setup.clone(),
            id,
            push_sum,
            baseline,
            AgentCheckpoint {
                id,
                scenario_hash: String::new(),
                completed: 0,
                theta: vec![0.0; setup.dim()],
                breve: Params::zeros(0, 0),
                p: Weights::One(1.0),
                q_baseline: BaselineState::default(),
                sent: None,
            },
        )
    }

    /// An agent resumed from a checkpoint taken at an iteration boundary; a checkpoint whose
    /// shape does not fit the scenario is refused, naming the field.
    pub fn restore(setup: Arc<Setup>, c: AgentCheckpoint) -> Result<AgentCore, String> {
        let (s, d) = (&setup.spec, setup.dim());
        if c.id >= setup.n() {
            return Err(format!(
                "field `core.id`: {} outside 0..{}",
                c.id,
                setup.n()
            ));
        }
        if c.theta.len() != d {
            return Err(format!("field `core.theta`: expected {d} values"));
        }
        let push_sum = ParamEstimates::restore(
            &setup.graph,
            s.estimates,
            s.kappa_p,
            c.id,
            d,
            &c.breve,
            &c.p,
        )?;
        let last_sent = match &c.sent {
            None => None,
            Some(sc) => {
                if sc.delta.len() != d {
                    return Err(format!("field `core.sent.delta`: expected {d} values"));
                }
                if sc.actions.is_empty() || sc.relays.len() != setup.reward_radius() as usize {
                    return Err(format!(
                        "field `core.sent`: expected at least one action and {} relay rounds",
                        setup.reward_radius()
                    ));
                }
                Some(Sent {
                    t: c.completed,
                    mix: Some(push_sum.restore_sent(&sc.breve, &sc.p, "core.sent")?),
                    relays: sc.relays.clone(),
                    actions: sc.actions.clone(),
                    delta: Some(Arc::from(&sc.delta[..])),
                })
            }
        };
        let baseline = Baseline::restore(
            s.q_baseline,
            setup.baseline_shape(c.id),
            c.q_baseline.clone(),
            "core.q_baseline",
        )?;
        let mut core = AgentCore::assemble(setup.clone(), c.id, push_sum, baseline, c);
        core.last_sent = last_sent;
        Ok(core)
    }

    fn assemble(
        setup: Arc<Setup>,
        id: usize,
        push_sum: ParamEstimates,
        baseline: Baseline,
        c: AgentCheckpoint,
    ) -> AgentCore {
        let g = &setup.graph;
        let neighbours = g.neighbours(id).to_vec();
        let radius = setup.reward_radius();
        let origins = neighbours
            .iter()
            .map(|&l| {
                let mut rings = g.rings(l, radius.saturating_sub(1));
                rings.resize(radius as usize, Vec::new());
                rings
            })
            .collect();
        AgentCore {
            me: neighbours.partition_point(|&l| l < id),
            neighbours,
            policy_scope: g.k_hop(id, setup.spec.kappa_p),
            reward_scope: g.k_hop(id, radius),
            origins,
            push_sum,
            theta: c.theta,
            baseline,
            completed: c.completed,
            last_sent: None,
            work: None,
            spare: None,
            future: Vec::new(),
            id,
            setup,
        }
    }

    pub fn checkpoint(&self) -> AgentCheckpoint {
        let (breve, p) = self.push_sum.durable();
        AgentCheckpoint {
            id: self.id,
            scenario_hash: self.setup.hash.clone(),
            completed: self.completed,
            theta: self.theta.clone(),
            breve,
            p,
            q_baseline: self.baseline.durable().clone(),
            sent: self.last_sent.as_ref().map(|s| {
                let (breve, p) = self
                    .push_sum
                    .durable_sent(s.mix.as_ref().expect("an iteration's mix is kept"));
                SentCheckpoint {
                    p,
                    breve,
                    relays: s.relays.clone(),
                    actions: s.actions.clone(),
                    delta: s
                        .delta
                        .as_ref()
                        .expect("a completed iteration's change")
                        .to_vec(),
                }
            }),
        }
    }

    pub fn id(&self) -> usize {
        self.id
    }
    /// theta_i.
    pub fn theta(&self) -> &[f64] {
        &self.theta
    }
    /// breve-theta^i, p_i and theta-hat^i: the push-sum state (eq. 10, 20).
    pub fn push_sum(&self) -> &ParamEstimates {
        &self.push_sum
    }
    /// theta-hat^i of the iteration in progress, or of the last one (the rows it holds).
    pub fn estimates(&self) -> &HeldRows {
        self.push_sum.estimates()
    }
    pub fn completed(&self) -> u64 {
        self.completed
    }
    /// The one kind of message this agent waits for now, and from whom (None when idle):
    /// what a targeted resend request asks for.
    pub fn wanted(&self) -> Option<Want> {
        let w = self.work.as_ref()?;
        let missing = |have: &dyn Fn(usize) -> bool| -> Vec<usize> {
            self.neighbours
                .iter()
                .enumerate()
                .filter(|(k, _)| !have(*k))
                .map(|(_, &l)| l)
                .collect()
        };
        let (what, from) = match w.stage {
            Stage::Mixing => (Wanted::Mix, missing(&|k| self.push_sum.already_filed(k))),
            Stage::Rollout => (Wanted::Observation { step: w.next_step }, Vec::new()),
            Stage::Relay(r) => (
                Wanted::Relay { round: r },
                missing(&|k| w.relays[r as usize - 1][k].is_some()),
            ),
            Stage::Deltas => (Wanted::Delta, missing(&|k| w.deltas[k].is_some())),
        };
        Some(Want {
            iteration: w.t,
            what,
            from,
        })
    }

    /// What the agent waits for, naming the missing senders (for timeout errors).
    pub fn waiting_for(&self) -> String {
        match self.wanted() {
            Some(want) => want.to_string(),
            None => format!("the start of iteration {} (idle)", self.completed + 1),
        }
    }

    /// True while no iteration is in progress.
    pub fn is_idle(&self) -> bool {
        self.work.is_none()
    }

    /// Feeds one input; outputs are appended to `out`.
    pub fn handle(
        &mut self,
        input: AgentInput,
        out: &mut Vec<AgentOutput>,
    ) -> Result<(), DriverError> {
        match input {
            AgentInput::Start(t) => self.start(t, out),
            AgentInput::Resend { to, since } => {
                self.resend(to, since, out);
                Ok(())
            }
            AgentInput::Want { to, want } => {
                self.answer(to, &want, out);
                Ok(())
            }
            other => {
                let t = match &other {
                    AgentInput::Observation(o) => o.iteration,
                    AgentInput::Neighbour(m) => m.iteration,
                    AgentInput::Start(_) | AgentInput::Resend { .. } | AgentInput::Want { .. } => {
                        unreachable!()
                    }
                };
                let current = self.work.as_ref().map(|w| w.t);
                if t <= self.completed {
                    drop_input(
                        out,
                        DropKind::Stale,
                        format!("iteration {t} is already complete"),
                    );
                } else if Some(t) == current {
                    self.accept(other, out);
                    self.advance(out);
                } else if t == self.completed + 1 + current.is_some() as u64 {
                    if self.future.len() >= 64 * (self.neighbours.len() + 1) + 4096 {
                        drop_input(
                            out,
                            DropKind::Invalid,
                            format!("too many early inputs for iteration {t}"),
                        );
                    } else {
                        self.future.push(other);
                    }
                } else {
                    drop_input(
                        out,
                        DropKind::Invalid,
                        format!(
                            "iteration {t} is too far ahead (completed {})",
                            self.completed
                        ),
                    );
                }
                Ok(())
            }
        }
    }

    fn start(&mut self, t: u64, out: &mut Vec<AgentOutput>) -> Result<(), DriverError> {
        if self.work.is_some() || t != self.completed + 1 {
            return Err(DriverError(format!(
                "agent {}: Start({t}) but the last completed iteration is {} and one is {}in progress",
                self.id,
                self.completed,
                if self.work.is_some() { "" } else { "not " }
            )));
        }
        let mut work = self.spare.take().unwrap_or_else(|| {
            Work::new(
                self.reward_scope.len(),
                self.neighbours.len(),
                self.setup.reward_radius(),
            )
        });
        let old_mix = work.sent.mix.take();
        work.reset(t, rng::stream(self.setup.spec.seed, Who::Agent(self.id), t));
        // eq. (10), sending side: (p_{i,t}, breve-theta^i_t), or the entries each neighbour's
        // balls need (the global message is one vector shared by all).
        let sent = self.push_sum.snapshot_into(old_mix);
        for (k, &l) in self.neighbours.iter().enumerate() {
            out.push(AgentOutput::Send(NeighbourMsg {
                iteration: t,
                from: self.id,
                to: l,
                body: self.push_sum.message(&sent, k),
            }));
        }
        work.sent.mix = Some(sent);
        self.work = Some(work);
        let (now, later): (Vec<_>, Vec<_>) = std::mem::take(&mut self.future)
            .into_iter()
            .partition(|i| match i {
                AgentInput::Observation(o) => o.iteration == t,
                AgentInput::Neighbour(m) => m.iteration == t,
                AgentInput::Start(_) | AgentInput::Resend { .. } | AgentInput::Want { .. } => false,
            });
        self.future = later;
        for input in now {
            self.accept(input, out);
        }
        self.advance(out);
        Ok(())
    }

    /// Validates an input of the current iteration and files it; `advance` uses it.
    fn accept(&mut self, input: AgentInput, out: &mut Vec<AgentOutput>) {
        let n = self.setup.n();
        let d = self.setup.dim();
        let kappa_p = self.setup.spec.kappa_p;
        let radius = self.setup.reward_radius();
        let (n_states, n_actions) = (self.setup.env.n_states(), self.setup.env.n_actions());
        let id = self.id;
        let w = self.work.as_mut().expect("accept runs inside an iteration");
        match input {
            AgentInput::Start(_) | AgentInput::Resend { .. } | AgentInput::Want { .. } => {
                unreachable!()
            }
            AgentInput::Observation(o) => {
                let slot = o.step as usize;
                let slot = slot.wrapping_sub(w.next_step as usize);
                if o.step < w.next_step || w.obs.is_filled(slot) {
                    return drop_input(
                        out,
                        DropKind::Duplicate,
                        format!("observation of step {} again", o.step),
                    );
                }
                if o.step > w.next_step + MAX_STEPS_AHEAD {
                    return drop_input(
                        out,
                        DropKind::Invalid,
                        format!(
                            "observation of step {} is too far ahead of step {}",
                            o.step, w.next_step
                        ),
                    );
                }
                if let Err(e) = check_observation(&o, n_states, self.setup.env.reward_bound()) {
                    return drop_input(
                        out,
                        DropKind::Invalid,
                        format!("observation of step {}: {e}", o.step),
                    );
                }
                w.obs.file(slot, o);
            }
            AgentInput::Neighbour(m) => {
                let from = m.from;
                if m.to != id {
                    return drop_input(
                        out,
                        DropKind::Invalid,
                        format!("message for agent {} delivered to agent {id}", m.to),
                    );
                }
                let Ok(pos) = self.neighbours.binary_search(&from) else {
                    return drop_input(
                        out,
                        DropKind::Invalid,
                        format!(
                            "{} from agent {from}, which is not a neighbour of {id}",
                            m.body.kind()
                        ),
                    );
                };
                let _ = n;
                match m.body {
                    body @ (NeighbourBody::Mix(_) | NeighbourBody::LocalMix(_)) => {
                        if w.stage > Stage::Mixing || self.push_sum.already_filed(pos) {
                            return drop_input(
                                out,
                                DropKind::Duplicate,
                                format!("mix from {from} again"),
                            );
                        }
                        if let Err(e) = self.push_sum.file(pos, from, body) {
                            return drop_input(out, DropKind::Invalid, e);
                        }
                    }
                    NeighbourBody::Relay(relay) => {
                        let r = relay.round;
                        if r == 0 || r > radius {
                            return drop_input(
                                out,
                                DropKind::Invalid,
                                format!("relay from {from}: round {r} outside 1..={radius}"),
                            );
                        }
                        let slot = &mut w.relays[r as usize - 1][pos];
                        if w.stage > Stage::Relay(r) || slot.is_some() {
                            return drop_input(
                                out,
                                DropKind::Duplicate,
                                format!("relay round {r} from {from} again"),
                            );
                        }
                        let t2 = w.horizons.map(|h| h.t2);
                        let expected = &self.origins[pos][r as usize - 1];
                        if let Err(e) =
                            check_relay(&relay, from, expected, kappa_p, n_states, n_actions, t2)
                        {
                            return drop_input(
                                out,
                                DropKind::Invalid,
                                format!("relay round {r} from {from}: {e}"),
                            );
                        }
                        *slot = Some((relay, t2.is_some()));
                        w.relay_count[r as usize - 1] += 1;
                    }
                    NeighbourBody::Delta(delta) => {
                        if w.stage > Stage::Deltas || w.deltas[pos].is_some() {
                            return drop_input(
                                out,
                                DropKind::Duplicate,
                                format!("delta from {from} again"),
                            );
                        }
                        if delta.delta.len() != d || !all_finite(&delta.delta) {
                            return drop_input(
                                out,
                                DropKind::Invalid,
                                format!("delta from {from}: expected {d} finite values"),
                            );
                        }
                        w.deltas[pos] = Some(delta.delta);
                        w.delta_count += 1;
                    }
                }
            }
        }
    }

    /// Completes every stage whose inputs are all in.
    fn advance(&mut self, out: &mut Vec<AgentOutput>) {
        loop {
            let Some(w) = self.work.as_ref() else { return };
            let progressed = match w.stage {
                Stage::Mixing => self.try_mix(),
                Stage::Rollout => self.try_step(out),
                Stage::Relay(r) => self.try_relay(r, out),
                Stage::Deltas => self.try_deltas(out),
            };
            if !progressed {
                return;
            }
        }
    }

    /// eq. (10): p_{i,t+1} and theta-hat^i_t from the neighbours' (p, breve-theta).
    fn try_mix(&mut self) -> bool {
        if !self.push_sum.ready() {
            return false;
        }
        self.push_sum.mix();
        let w = self.work.as_mut().expect("in an iteration");
        w.own_table.resize(self.setup.dim(), 0.0);
        self.setup
            .policy
            .table_into(self.id, self.push_sum.estimates(), &mut w.own_table);
        w.stage = Stage::Rollout;
        true
    }

    /// One rollout step: act on the next observation in step order.
    fn try_step(&mut self, out: &mut Vec<AgentOutput>) -> bool {
        let na = self.setup.env.n_actions();
        let w = self.work.as_mut().expect("in an iteration");
        // Taken from its slot; the slot goes when the step is done (an invalid observation
        // leaves it empty for a valid copy).
        let Some(o) = w.obs.take_front() else {
            return false;
        };
        let h = match w.horizons {
            Some(h) => h,
            None if o.step == 0 => {
                let h = Horizons { t1: o.t1, t2: o.t2 };
                w.horizons = Some(h);
                h
            }
            None => unreachable!("steps are taken in order from 0"),
        };
        if (o.t1, o.t2) != (h.t1, h.t2) || o.done != (o.step == h.steps()) || o.step > h.steps() {
            drop_input(
                out,
                DropKind::Invalid,
                format!(
                    "observation of step {} disagrees with T1 = {}, T2 = {}",
                    o.step, h.t1, h.t2
                ),
            );
            return true;
        }
        if o.step > 0 {
            let r = o.reward.expect("checked: reward present after step 0");
            if o.step - 1 >= h.t1 {
                w.rewards.push(r);
            }
        }
        w.next_step += 1;
        w.obs.shift();
        if o.done {
            let me = self
                .reward_scope
                .binary_search(&self.id)
                .expect("i in its scope");
            w.known[me] = Some(Known {
                snapshot: w.snapshot,
                rewards: Arc::from(w.rewards.as_slice()),
            });
            self.send_reports(1, vec![self.id], out);
            return true;
        }
        let s = o.state;
        let a = rng::categorical(&mut w.rng, &w.own_table[s * na..(s + 1) * na]);
        if o.step == h.t1 {
            w.snapshot = Some((s, a));
        }
        let action = Action {
            iteration: w.t,
            step: o.step,
            action: a,
        };
        w.sent.actions.push(a);
        out.push(AgentOutput::Act(action));
        true
    }

    /// Sends relay round `round` carrying the given origins, and enters that round.
    fn send_reports(&mut self, round: u32, origins: Vec<usize>, out: &mut Vec<AgentOutput>) {
        let kappa_p = self.setup.spec.kappa_p;
        let scope = &self.reward_scope;
        let w = self.work.as_mut().expect("in an iteration");
        let reports: Arc<[Report]> = origins
            .iter()
            .map(|o| {
                let pos = scope
                    .binary_search(o)
                    .expect("reported origins are in scope");
                let k = w.known[pos].as_ref().expect("reported origins are known");
                Report {
                    origin: *o,
                    snapshot: if round <= kappa_p { k.snapshot } else { None },
                    rewards: k.rewards.clone(),
                }
            })
            .collect();
        let relay = Relay { round, reports };
        for &l in &self.neighbours {
            out.push(AgentOutput::Send(NeighbourMsg {
                iteration: w.t,
                from: self.id,
                to: l,
                body: NeighbourBody::Relay(relay.clone()),
            }));
        }
        w.sent.relays.push(relay);
        w.stage = Stage::Relay(round);
    }

    fn try_relay(&mut self, r: u32, out: &mut Vec<AgentOutput>) -> bool {
        let kappa_p = self.setup.spec.kappa_p;
        let radius = self.setup.reward_radius();
        let (n_states, n_actions) = (self.setup.env.n_states(), self.setup.env.n_actions());
        let scope = &self.reward_scope;
        let w = self.work.as_mut().expect("in an iteration");
        let t2 = w.horizons.expect("relay follows the rollout").t2;
        let idx = r as usize - 1;
        // Messages filed before T2 was known are checked now.
        for (k, slot) in w.relays[idx].iter_mut().enumerate() {
            if let Some((m, checked @ false)) = slot {
                *checked = true;
                let from = self.neighbours[k];
                let expected = &self.origins[k][idx];
                if let Err(e) =
                    check_relay(m, from, expected, kappa_p, n_states, n_actions, Some(t2))
                {
                    drop_input(
                        out,
                        DropKind::Invalid,
                        format!("relay round {r} from {from}: {e}"),
                    );
                    *slot = None;
                    w.relay_count[idx] -= 1;
                }
            }
        }
        if w.relay_count[idx] < self.neighbours.len() {
            return false;
        }
        let mut learnt = Vec::new();
        for slot in w.relays[idx].iter_mut() {
            let (msg, _) = slot.take().expect("all relays in");
            for rep in msg.reports.iter() {
                let pos = scope
                    .binary_search(&rep.origin)
                    .expect("checked: origins within the relay radius");
                if w.known[pos].is_none() {
                    learnt.push(rep.origin);
                    w.known[pos] = Some(Known {
                        snapshot: rep.snapshot,
                        rewards: rep.rewards.clone(),
                    });
                }
            }
        }
        learnt.sort_unstable();
        if r < radius {
            self.send_reports(r + 1, learnt, out);
        } else {
            self.update(out);
        }
        true
    }

    /// eq. (16)-(19): the local policy update, then the change goes to the neighbours.
    fn update(&mut self, out: &mut Vec<AgentOutput>) {
        let s = &self.setup;
        let w = self.work.as_mut().expect("in an iteration");
        let scope = &self.reward_scope;
        let known = |j: usize| {
            let pos = scope.binary_search(&j).expect("in scope");
            w.known[pos]
                .as_ref()
                .expect("the relay reached N^(kappa_p+kappa_r)_i")
        };
        let rewards: Vec<&[f64]> = self
            .reward_scope
            .iter()
            .map(|&j| &known(j).rewards[..])
            .collect();
        let q = q_hat(&rewards, s.gamma().sqrt(), s.n());
        let snapshot: Vec<(usize, usize, usize)> = self
            .policy_scope
            .iter()
            .map(|&j| {
                let (sj, aj) = known(j).snapshot.expect("snapshots cover N^kappa_p_i");
                (j, sj, aj)
            })
            .collect();
        // Beyond the paper (optional): subtract b_i, fixed before this sample, then learn.
        let b = self
            .baseline
            .take(q, &snapshot, &self.reward_scope, &rewards);
        let grad = baselined_gradient(
            &s.policy,
            self.id,
            &snapshot,
            self.push_sum.estimates(),
            q,
            &b,
            s.gamma(),
        );
        let eta = s.spec.step_size.at(w.t);
        let mut delta: Arc<[f64]> = std::iter::repeat_n(0.0, grad.len()).collect();
        let change = Arc::get_mut(&mut delta).expect("just made, not shared");
        for ((th, gr), c) in self.theta.iter_mut().zip(&grad).zip(change) {
            let new = *th + eta * gr;
            *c = new - *th;
            *th = new;
        }
        for &l in &self.neighbours {
            out.push(AgentOutput::Send(NeighbourMsg {
                iteration: w.t,
                from: self.id,
                to: l,
                body: NeighbourBody::Delta(Delta {
                    delta: delta.clone(),
                }),
            }));
        }
        w.sent.delta = Some(delta);
        w.stage = Stage::Deltas;
    }

    /// eq. (20): breve-theta^i_{t+1}; the iteration is complete.
    fn try_deltas(&mut self, out: &mut Vec<AgentOutput>) -> bool {
        let w = self.work.as_ref().expect("in an iteration");
        if w.delta_count < self.neighbours.len() {
            return false;
        }
        let mut w = self.work.take().expect("in an iteration");
        let me = self.me;
        self.push_sum.correct(|c| {
            let delta = if c == me {
                w.sent
                    .delta
                    .as_ref()
                    .expect("the change was sent before the deltas stage")
            } else {
                w.deltas[c - (c > me) as usize]
                    .as_ref()
                    .expect("all deltas in")
            };
            &delta[..]
        });
        self.completed = w.t;
        // This iteration's messages stay answerable during the next one; the buffers of the
        // one before are recycled.
        let last = self.last_sent.get_or_insert_with(Sent::default);
        std::mem::swap(last, &mut w.sent);
        out.push(AgentOutput::Done(w.t));
        self.spare = Some(w);
        true
    }
}

impl AgentCore {
    /// Answers `Resend { to, since }`: what this agent still holds of iteration `since` and
    /// later for `to` goes out again.
    fn resend(&mut self, to: Peer, since: u64, out: &mut Vec<AgentOutput>) {
        let held = self.held().filter(|s| s.t >= since);
        match to {
            Peer::Agent(l) => {
                let Some(k) = self.neighbour_position(l, out) else {
                    return;
                };
                for sent in held {
                    sent.resend_to_neighbour(&self.push_sum, (self.id, l, k), None, out);
                }
            }
            Peer::Env => held.for_each(|sent| sent.resend_to_env(None, out)),
        }
    }

    /// Answers `Want { to, want }`: the one message asked for, if this agent is a sender
    /// named and still holds it.
    fn answer(&mut self, to: Peer, want: &Want, out: &mut Vec<AgentOutput>) {
        if !want.from.contains(&self.id) {
            return;
        }
        let Some(sent) = self.held().find(|s| s.t == want.iteration) else {
            return;
        };
        match (to, want.what) {
            (Peer::Env, Wanted::Action { step }) => sent.resend_to_env(Some(step), out),
            (Peer::Agent(l), what @ (Wanted::Mix | Wanted::Relay { .. } | Wanted::Delta)) => {
                if let Some(k) = self.neighbour_position(l, out) {
                    sent.resend_to_neighbour(&self.push_sum, (self.id, l, k), Some(what), out);
                }
            }
            _ => {} // not a message this agent sends to `to`
        }
    }

    /// What the last completed iteration and the one in progress sent, oldest first.
    fn held(&self) -> impl Iterator<Item = &Sent> {
        self.last_sent
            .iter()
            .chain(self.work.as_ref().map(|w| &w.sent))
    }

    /// Position of `l` among the neighbours; a request from a non-neighbour is dropped.
    fn neighbour_position(&self, l: usize, out: &mut Vec<AgentOutput>) -> Option<usize> {
        let k = self.neighbours.binary_search(&l).ok();
        if k.is_none() {
            drop_input(
                out,
                DropKind::Invalid,
                format!(
                    "resend request from agent {l}, which is not a neighbour of {}",
                    self.id
                ),
            );
        }
        k
    }
}

/// How far ahead of the step being acted on an observation may be filed.
const MAX_STEPS_AHEAD: u64 = 1024;

fn drop_input(out: &mut Vec<AgentOutput>, kind: DropKind, reason: String) {
    out.push(AgentOutput::Dropped { kind, reason });
}

fn check_observation(o: &Observation, n_states: usize, reward_bound: f64) -> Result<(), String> {
    if o.state >= n_states {
        return Err(format!("state {} outside 0..{n_states}", o.state));
    }
    match (o.step, o.reward) {
        (0, Some(_)) => Err("a reward at step 0".into()),
        (0, None) => Ok(()),
        (_, None) => Err("no reward".into()),
        (_, Some(r)) if !r.is_finite() || r.abs() > reward_bound * (1.0 + 1e-9) => Err(format!(
            "reward {r} outside [-{reward_bound}, {reward_bound}]"
        )),
        _ => Ok(()),
    }
}

/// A relay round r from neighbour `from` carries exactly the origins at r - 1 hops from it,
/// with snapshots iff r <= kappa_p and T2 + 1 rewards each (checked once T2 is known).
fn check_relay(
    m: &Relay,
    from: usize,
    expected: &[usize],
    kappa_p: u32,
    n_states: usize,
    n_actions: usize,
    t2: Option<u64>,
) -> Result<(), String> {
    if !m
        .reports
        .iter()
        .map(|r| r.origin)
        .eq(expected.iter().copied())
    {
        let got: Vec<usize> = m.reports.iter().map(|r| r.origin).collect();
        return Err(format!(
            "origins {got:?}, expected those {} hops from {from} in order: {expected:?}",
            m.round - 1
        ));
    }
    for rep in m.reports.iter() {
        match (rep.snapshot, m.round <= kappa_p) {
            (Some((s, a)), true) if s < n_states && a < n_actions => {}
            (Some(_), true) => return Err(format!("snapshot of {} out of range", rep.origin)),
            (None, false) => {}
            (Some(_), false) => {
                return Err(format!(
                    "snapshot of {} beyond kappa_p = {kappa_p} hops",
                    rep.origin
                ))
            }
            (None, true) => return Err(format!("snapshot of {} missing", rep.origin)),
        }
        if !all_finite(&rep.rewards) {
            return Err(format!("non-finite reward of {}", rep.origin));
        }
        if let Some(t2) = t2 {
            if rep.rewards.len() as u64 != t2 + 1 {
                return Err(format!(
                    "{} rewards of {}, expected T2 + 1 = {}",
                    rep.rewards.len(),
                    rep.origin,
                    t2 + 1
                ));
            }
        }
    }
    Ok(())
}

/// Cache hints for the in-process runner, which knows the next inputs before it delivers
/// them. They read no value of the core and change none (`prefetch`).
impl AgentCore {
    /// The lines `handle` reads for every input (`completed` and the iteration's work, laid
    /// out together by `repr(C)`), without reading them: for an input two deliveries ahead.
    pub fn prefetch_state(&self) {
        prefetch::line(&self.completed);
        prefetch::lines_of(&self.work);
    }

    /// The heap lines `handle(input)` will touch, found through this core's (by now cached)
    /// fields: for the next input. An observation's step reads one row of the own policy
    /// table and appends to the reward and action logs.
    pub fn prefetch_for(&self, input: &AgentInput) {
        let Some(w) = self.work.as_ref() else { return };
        match input {
            AgentInput::Observation(o) => {
                let na = self.setup.env.n_actions();
                if let Some(row) = w.own_table.get(o.state * na) {
                    prefetch::line(row);
                }
                prefetch::line(w.rewards.as_ptr().wrapping_add(w.rewards.len()));
                prefetch::line(w.sent.actions.as_ptr().wrapping_add(w.sent.actions.len()));
            }
            AgentInput::Neighbour(_) => prefetch::line(self.neighbours.as_ptr()),
            AgentInput::Start(_) | AgentInput::Resend { .. } | AgentInput::Want { .. } => {}
        }
    }
}
