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
//!
//! This file keeps the inputs and outputs, the order of the stages (`handle`, `start`,
//! `accept`, `advance`); each stage has a file of its own: `rollout` (1-2), `relay` (3),
//! `update` (4-5), `resend` (what was sent, for loss recovery), `checkpoint`, `work` (the
//! iteration's buffers) and `cache` (prefetch hints).

mod cache;
mod checkpoint;
mod epoch;
mod relay;
mod resend;
mod rollout;
mod update;
mod work;

use relay::check_relay;
use resend::Sent;
use work::{Known, Work};

use crate::learn::critic::{Critic, CriticState};
use crate::learn::estimator::{baselined_gradient, every_step_gradient, q_hat, q_hats, Horizons};
use crate::learn::optimizer::OptimizerState;
use crate::learn::q_baseline::{Baseline, BaselineState};
use crate::model::params::{HeldRows, Params};
use crate::model::prefetch;
use crate::model::rng::{self, Stream, Who};
use crate::protocol::estimates::{all_finite, ParamEstimates, SentMix, Weights};
use crate::protocol::scenario::Setup;
use crate::protocol::wire::{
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

impl AgentInput {
    /// The iteration an observation or a neighbour's message belongs to (None for the
    /// others, which are not of one iteration).
    pub fn iteration(&self) -> Option<u64> {
        match self {
            AgentInput::Observation(o) => Some(o.iteration),
            AgentInput::Neighbour(m) => Some(m.iteration),
            AgentInput::Start(_) | AgentInput::Resend { .. } | AgentInput::Want { .. } => None,
        }
    }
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
    #[serde(with = "crate::model::f64_bytes")]
    pub theta: Vec<f64>,
    /// breve-theta^i: one row per agent it estimates, in ascending id order (all N with the
    /// paper's push-sum, N^R_i with the localized one).
    pub breve: Params,
    /// p_i: a number (global push-sum) or one weight per row of `breve` (localized).
    pub p: Weights,
    /// The Q-hat baseline's learnt means (empty without one).
    #[serde(default)]
    pub q_baseline: BaselineState,
    /// The optimizer's moments (beyond the paper; empty with eq. (19)).
    #[serde(default, skip_serializing_if = "OptimizerState::is_empty")]
    pub optimizer: OptimizerState,
    /// The critic q_i (beyond the paper; absent without one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic: Option<CriticState>,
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
    #[serde(with = "crate::model::f64_bytes")]
    pub delta: Vec<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Stage {
    Mixing,
    Rollout,
    Relay(u32),
    Deltas,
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
    /// The moments of an adaptive step (beyond the paper; `optimizer`).
    optimizer: OptimizerState,
    /// q_i of the lambda-returns (beyond the paper; `critic`).
    critic: Option<Critic>,
    /// What was sent in iteration `completed` (restored from the checkpoint after a restart).
    last_sent: Option<Sent>,
    /// The buffers of the last iteration, for reuse.
    spare: Option<Work>,
    /// Inputs for the next iteration, kept until it starts.
    future: Vec<AgentInput>,
}

impl AgentCore {
    /// A fresh agent: theta_{i,1} = breve-theta^i_{j,1} = 0, p_{i,1} = 1 (Algorithm 1); with
    /// the scenario's `initial_theta` (beyond the paper), theta_{i,1} and breve-theta^i_{j,1}
    /// are its rows.
    pub fn new(setup: Arc<Setup>, id: usize) -> AgentCore {
        let s = &setup.spec;
        let mut push_sum =
            ParamEstimates::new(&setup.graph, s.estimates, s.kappa_p, id, setup.dim());
        if let Some(rows) = &s.initial_theta {
            push_sum.start_from(rows);
        }
        let theta = setup.initial_row(id);
        let baseline = Baseline::new(s.q_baseline, setup.baseline_shape(id));
        let critic = setup.new_critic(id);
        AgentCore::assemble(
            setup.clone(),
            id,
            (push_sum, baseline, critic),
            AgentCheckpoint {
                id,
                scenario_hash: String::new(),
                completed: 0,
                theta,
                breve: Params::zeros(0, 0),
                p: Weights::One(1.0),
                q_baseline: BaselineState::default(),
                optimizer: OptimizerState::default(),
                critic: None,
                sent: None,
            },
        )
    }

    /// A core from its learnt parts (push-sum, baseline, critic) and a checkpoint's rest.
    fn assemble(
        setup: Arc<Setup>,
        id: usize,
        (push_sum, baseline, critic): (ParamEstimates, Baseline, Option<Critic>),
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
            optimizer: c.optimizer,
            critic,
            completed: c.completed,
            last_sent: None,
            work: None,
            spare: None,
            future: Vec::new(),
            id,
            setup,
        }
    }

    /// The setup of the epoch this core runs under.
    pub fn setup(&self) -> &Arc<Setup> {
        &self.setup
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

    /// Drops the inputs held for the next iteration if it is `b` or later, and returns them:
    /// a membership decision that takes effect at `b` makes them stale (they were sent under
    /// the generation before it, and their senders redo iteration `b` under the new one).
    /// Without this they would be filed under the new epoch's layout when `b` starts.
    pub fn drop_held_from(&mut self, b: u64) -> Vec<AgentInput> {
        let (stale, keep): (Vec<_>, Vec<_>) = std::mem::take(&mut self.future)
            .into_iter()
            .partition(|i| i.iteration().is_some_and(|t| t >= b));
        self.future = keep;
        stale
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
                let t = other
                    .iteration()
                    .expect("an observation or a neighbour's message");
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
            .partition(|i| i.iteration() == Some(t));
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
        let radius = self.setup.reward_radius();
        let n_states = self.setup.env.n_states();
        let features = self.setup.policy.features();
        let observed = features.is_observed().then(|| features.n_features());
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
                let bound = self.setup.env.reward_bound();
                if let Err(e) = check_observation(&o, n_states, observed, bound) {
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
                            drop_input(out, DropKind::Invalid, e);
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
                        let h = w.horizons;
                        let expected = &self.origins[pos][r as usize - 1];
                        let estimator = self.setup.estimator_shape();
                        if let Err(e) =
                            check_relay(&relay, from, expected, estimator, &self.setup.policy, h)
                        {
                            return drop_input(
                                out,
                                DropKind::Invalid,
                                format!("relay round {r} from {from}: {e}"),
                            );
                        }
                        *slot = Some((relay, h.is_some()));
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
}

/// How far ahead of the step being acted on an observation may be filed.
const MAX_STEPS_AHEAD: u64 = 1024;

fn drop_input(out: &mut Vec<AgentOutput>, kind: DropKind, reason: String) {
    out.push(AgentOutput::Dropped { kind, reason });
}

/// `observed`: F, with a model that answers feature vectors (then `state` is not read).
fn check_observation(
    o: &Observation,
    n_states: usize,
    observed: Option<usize>,
    reward_bound: f64,
) -> Result<(), String> {
    match observed {
        None if !o.features.is_empty() => {
            return Err("a feature vector, but the model answers states".into())
        }
        None if o.state >= n_states => {
            return Err(format!("state {} outside 0..{n_states}", o.state))
        }
        None => {}
        Some(f) if o.features.len() != f => {
            return Err(format!(
                "a feature vector of {} values, expected F = {f}",
                o.features.len()
            ))
        }
        Some(_) if !all_finite(&o.features) => return Err("a non-finite feature value".into()),
        Some(_) => {}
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
