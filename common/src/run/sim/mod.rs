//! The in-process runner's engine: N agent cores and the environment core connected by a
//! simulated network (a queue delivered newest-first, or FIFO under faults), carrying the
//! same wire types as the real network.
//! Deterministic and IO-free; the `dscp run` command adds the clock, files and plots.
//!
//! Faults can be injected, seeded: lost, duplicated and delayed messages (`set_faults`) and
//! process crashes (`set_crashes`: the process restarts from its last durable checkpoint and
//! asks its peers to resend). Recovery is the deployment's: when the network falls silent
//! before the iteration is complete (the simulated timeout), every process still waiting
//! publishes `Resend` requests and the cores answer them.

use crate::model::params::Params;
use crate::protocol::agent::{AgentCheckpoint, AgentCore, AgentInput, AgentOutput};
use crate::protocol::env_core::{EnvCheckpoint, EnvCore, EnvInput, EnvOutput};
use crate::protocol::epochs::EpochSetups;
use crate::protocol::scenario::Setup;
use crate::protocol::wire::Peer;
use std::collections::VecDeque;
use std::sync::Arc;

mod faults;
mod network;
mod recovery;

pub use faults::{Crash, Faults};

/// How messages cross the simulated network.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transport {
    /// Moved as values.
    Direct,
    /// Encoded to JSON and decoded again, as on the wire.
    Json,
}

enum Envelope {
    ToAgent(usize, AgentInput),
    ToEnv(EnvInput),
}

/// Counts of what crossed the simulated network.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SimStats {
    pub messages: u64,
    /// JSON bytes (Transport::Json only).
    pub bytes: u64,
    /// Inputs the cores dropped, with the first few reasons.
    pub dropped: u64,
    /// Copies injected by `set_faults`.
    pub duplicated: u64,
    /// Messages lost by `set_faults` (every one must be recovered).
    pub lost: u64,
    /// Deliveries postponed by `set_faults`.
    pub delayed: u64,
    /// Times the network fell silent before an iteration was complete (each one is a round
    /// of resend requests: targeted ones, naming the message each waiting process misses).
    pub recovery_rounds: u64,
    /// Rounds that asked for everything held instead (after two rounds in a row in which
    /// no process took an input: the last resort, as `--resend-after` is in a deployment).
    pub full_rounds: u64,
    /// Observations, neighbour messages and actions the cores took (not dropped).
    pub taken: u64,
    /// Crashes injected by `set_crashes` (each followed by a restart from the checkpoint).
    pub restarts: u64,
    /// Membership epochs switched to, and the push-sum rows kept and restarted at the
    /// switches (`ParamEstimates::reseed`).
    pub epochs: u64,
    pub rows_kept: u64,
    pub rows_restarted: u64,
    pub drop_reasons: Vec<String>,
}

/// Rounds of resend requests one iteration may take before the run fails.
const MAX_RECOVERY_ROUNDS: u64 = 10_000;

pub struct InProcess {
    setup: Arc<Setup>,
    agents: Vec<AgentCore>,
    env: EnvCore,
    queue: VecDeque<Envelope>,
    transport: Transport,
    /// Deliver in a seeded random order instead of newest-first (FIFO with faults).
    reorder: Option<crate::model::rng::Stream>,
    faults: Option<(Faults, crate::model::rng::Stream)>,
    /// Pending crashes, soonest last; with any, the checkpoints are kept at each boundary.
    crashes: Vec<Crash>,
    durable_agents: Vec<AgentCheckpoint>,
    durable_env: EnvCheckpoint,
    /// Each process begins the next iteration as soon as it completes one, up to this.
    target: u64,
    stats: SimStats,
    agent_out: Vec<AgentOutput>,
    env_out: Vec<EnvOutput>,
    /// Answers a served environment's questions (`set_model`), at once, as a model process
    /// would over Zenoh.
    model: Option<Model>,
    /// The setups of the membership epochs (`with_membership`); None when the graph is
    /// fixed. `setup` is the current one.
    epochs: Option<EpochSetups>,
}

/// A served model as the in-process runner asks it: the answer to each question, or why
/// there is none (a model over Zenoh that failed or did not answer in time).
pub type Model = Arc<
    dyn Fn(
            &crate::protocol::served::ModelQuery,
        ) -> Result<crate::protocol::served::ModelReply, String>
        + Send
        + Sync,
>;

impl InProcess {
    pub fn new(setup: Arc<Setup>) -> InProcess {
        let agents = (0..setup.n())
            .map(|i| AgentCore::new(setup.clone(), i))
            .collect();
        InProcess::with_agents(setup.clone(), agents, EnvCore::new(setup))
    }

    /// Resumes from checkpoints taken at the same iteration boundary.
    pub fn restore(
        setup: Arc<Setup>,
        checkpoints: Vec<AgentCheckpoint>,
    ) -> Result<InProcess, String> {
        let completed = checkpoints.first().map_or(0, |c| c.completed);
        if let Some(c) = checkpoints.iter().find(|c| c.completed != completed) {
            return Err(format!(
                "agent {}'s checkpoint is of iteration {}, the others' of {completed}",
                c.id, c.completed
            ));
        }
        let agents = checkpoints
            .into_iter()
            .map(|c| AgentCore::restore(setup.clone(), c))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(InProcess::with_agents(
            setup.clone(),
            agents,
            EnvCore::resume(setup, completed),
        ))
    }

    /// Resumes a run with membership changes after iteration `completed` from every id's
    /// checkpoint: a member of the epoch of `completed` under that epoch (its checkpoint of
    /// `completed`), one that has left under the epoch of its last iteration (idle, keeping
    /// its theta), one that has not joined yet as `with_epochs` starts it; the switches at
    /// the boundaries after `completed` happen as in the uninterrupted run.
    pub fn restore_with_epochs(
        epochs: &EpochSetups,
        completed: u64,
        checkpoints: Vec<AgentCheckpoint>,
    ) -> Result<InProcess, String> {
        let now = epochs.at(completed).clone();
        if checkpoints.len() != epochs.universe() {
            return Err(format!(
                "{} agents' checkpoints for a universe of {} ids",
                checkpoints.len(),
                epochs.universe()
            ));
        }
        let mut agents = Vec::with_capacity(checkpoints.len());
        for (i, c) in checkpoints.into_iter().enumerate() {
            if c.id != i {
                return Err(format!("checkpoint {i} is agent {}'s", c.id));
            }
            let core = match epochs.last_iteration(i, completed) {
                Some(last) if c.completed != last => {
                    return Err(format!(
                        "agent {i}'s checkpoint is of iteration {}, its last iteration as a member up to {completed} is {last}",
                        c.completed
                    ))
                }
                Some(last) => AgentCore::restore(epochs.at(last).clone(), c)?,
                None => AgentCore::new(epochs.at(0).clone(), i),
            };
            agents.push(core);
        }
        let env = EnvCore::resume(now.clone(), completed);
        let mut run = InProcess::with_agents(now, agents, env);
        run.epochs = Some(epochs.clone());
        Ok(run)
    }

    fn with_agents(setup: Arc<Setup>, agents: Vec<AgentCore>, env: EnvCore) -> InProcess {
        InProcess {
            setup,
            agents,
            env,
            queue: VecDeque::new(),
            transport: Transport::Direct,
            reorder: None,
            faults: None,
            crashes: Vec::new(),
            durable_agents: Vec::new(),
            durable_env: EnvCheckpoint::default(),
            target: 0,
            stats: SimStats::default(),
            agent_out: Vec::new(),
            env_out: Vec::new(),
            model: None,
            epochs: None,
        }
    }

    /// A run whose members and graph change at the boundaries of `membership` (scripted or
    /// replayed from a recorded `membership.jsonl`): one core per id of the universe, of
    /// which only the current epoch's members run; at each boundary the members that stay
    /// switch to the new epoch (`AgentCore::switch_epoch`), new members join with a fresh core
    /// and those that left keep their last theta, idle.
    pub fn with_membership(
        base: &Arc<Setup>,
        membership: &crate::protocol::membership::Membership,
    ) -> Result<InProcess, String> {
        let epochs = EpochSetups::new(base.clone(), membership).map_err(|e| e.to_string())?;
        Ok(InProcess::with_epochs(&epochs))
    }

    /// `with_membership`, from the epochs' setups built already (one epoch: `new`).
    pub fn with_epochs(epochs: &EpochSetups) -> InProcess {
        let mut run = InProcess::new(epochs.at(0).clone());
        run.epochs = Some(epochs.clone());
        run
    }

    /// The first iteration of the epoch after the current one, if there is one.
    fn next_boundary(&self) -> Option<u64> {
        self.epochs.as_ref()?.next_boundary(self.setup.first)
    }

    /// The setup of the epoch that begins at iteration `first`, if one does.
    fn epoch_beginning_at(&self, first: u64) -> Option<Arc<Setup>> {
        self.epochs.as_ref()?.beginning_at(first).cloned()
    }

    /// Moves every process to the next epoch at its boundary (all idle there).
    fn switch_epoch(&mut self) -> Result<(), String> {
        let first = self.next_boundary().expect("a next epoch");
        let next = self.epoch_beginning_at(first).expect("found above");
        for &i in &next.members {
            if self.setup.is_member(i) {
                let r = self.agents[i].switch_epoch(next.clone())?;
                self.stats.rows_kept += r.kept as u64;
                self.stats.rows_restarted += r.restarted as u64;
            } else {
                let core = AgentCore::join(next.clone(), i, None)?;
                self.stats.rows_restarted += core.push_sum().ids().len() as u64;
                self.agents[i] = core;
            }
        }
        self.env.switch_epoch(next.clone())?;
        self.setup = next;
        self.stats.epochs += 1;
        Ok(())
    }

    /// The model that answers a served environment's questions (tests: a built-in
    /// environment's `served::reference_answer`, to check the served path bit for bit).
    pub fn set_model(&mut self, model: Model) {
        self.model = Some(model);
    }

    pub fn set_transport(&mut self, transport: Transport) {
        self.transport = transport;
    }

    /// Deliver messages in a random order drawn from `seed` (None: newest-first, FIFO with
    /// faults). The cores must reach bit-identical results whatever the order.
    pub fn set_reorder(&mut self, seed: Option<u64>) {
        self.reorder =
            seed.map(|s| crate::model::rng::stream(s, crate::model::rng::Who::Graph, u64::MAX));
    }

    /// Seeded message faults. Duplicates and delays must never change the result; losses
    /// must be recovered by resend requests (or the iteration fails with an error).
    pub fn set_faults(&mut self, faults: Faults) {
        let rng =
            crate::model::rng::stream(faults.seed, crate::model::rng::Who::Graph, u64::MAX - 1);
        self.faults = Some((faults, rng));
    }

    /// Crashes to inject (each restarts from the crashed process's last checkpoint).
    pub fn set_crashes(&mut self, mut crashes: Vec<Crash>) {
        crashes.sort_by_key(|c| std::cmp::Reverse(c.after_messages));
        self.crashes = crashes;
        self.durable_agents = self.checkpoints();
        self.durable_env = self.env.checkpoint();
    }

    pub fn setup(&self) -> &Arc<Setup> {
        &self.setup
    }

    pub fn agents(&self) -> &[AgentCore] {
        &self.agents
    }

    pub fn env(&self) -> &EnvCore {
        &self.env
    }

    pub fn env_mut(&mut self) -> &mut EnvCore {
        &mut self.env
    }

    pub fn stats(&self) -> &SimStats {
        &self.stats
    }

    /// The last completed iteration.
    pub fn completed(&self) -> u64 {
        self.env.completed()
    }

    /// The true parameters theta (row i = theta_i).
    pub fn thetas(&self) -> Params {
        Params::from_rows(
            &self
                .agents
                .iter()
                .map(|a| a.theta().to_vec())
                .collect::<Vec<_>>(),
        )
    }

    /// theta_t of the next iteration t (row i = theta_{i,t}): `thetas`, but an agent that joins
    /// at t (the first iteration of the next epoch) starts from its joining theta
    /// (`AgentCore::joining_theta`), which its core takes only at the boundary.
    pub fn thetas_at_next(&self) -> Params {
        let mut theta = self.thetas();
        let t = self.completed() + 1;
        let next = self.next_boundary().filter(|&f| f == t);
        if let Some(next) = next.and_then(|f| self.epoch_beginning_at(f)) {
            for &i in next.members.iter().filter(|&&i| !self.setup.is_member(i)) {
                theta
                    .row_mut(i)
                    .copy_from_slice(&AgentCore::joining_theta(&next, i));
            }
        }
        theta
    }

    pub fn checkpoints(&self) -> Vec<AgentCheckpoint> {
        self.agents.iter().map(|a| a.checkpoint()).collect()
    }

    /// The estimation errors (metrics.rs) of the last iteration's estimates against `theta`
    /// (the true parameters at its start).
    pub fn estimation_error(&self, theta: &Params) -> crate::run::metrics::EstimationError {
        crate::run::metrics::estimation_error(
            &self.setup,
            self.setup
                .members
                .iter()
                .map(|&i| (i, self.agents[i].estimates())),
            theta,
        )
    }

    /// Runs the next iteration to completion over the simulated network (every process
    /// waits for the others before starting the one after).
    pub fn run_iteration(&mut self) -> Result<u64, String> {
        let t = self.completed() + 1;
        self.run_to(t)?;
        Ok(t)
    }

    /// Runs to the end of iteration `target` with no barrier between iterations: like the
    /// deployed processes, each one begins its next iteration as soon as it completes one,
    /// so neighbours can be an iteration apart.
    ///
    /// Under membership changes every process stops at each boundary on the way, and all
    /// switch to the next epoch together.
    pub fn run_to(&mut self, target: u64) -> Result<(), String> {
        while let Some(first) = self.next_boundary().filter(|&f| f <= target) {
            self.run_segment(first - 1)?;
            self.switch_epoch()?;
        }
        self.run_segment(target)
    }

    fn run_segment(&mut self, target: u64) -> Result<(), String> {
        self.target = target;
        for k in 0..self.setup.members.len() {
            let i = self.setup.members[k];
            let a = &self.agents[i];
            if a.is_idle() && a.completed() < target {
                let start = AgentInput::Start(a.completed() + 1);
                self.queue.push_back(Envelope::ToAgent(i, start));
            }
        }
        if self.env.is_idle() && self.env.completed() < target {
            self.queue
                .push_back(Envelope::ToEnv(EnvInput::Start(self.env.completed() + 1)));
        }
        let mut rounds = 0;
        let (mut taken, mut stalls) = (self.stats.taken, 0);
        loop {
            while let Some(env) = self.next_message() {
                self.stats.messages += 1;
                // Crashes due at the same message happen together (correlated failures: a
                // host or a power cut taking several processes at once).
                let mut to_crashed = false;
                while self
                    .crashes
                    .last()
                    .is_some_and(|c| c.after_messages < self.stats.messages)
                {
                    let crash = self.crashes.pop().expect("checked");
                    self.crash(crash.who)?;
                    to_crashed |= match (&env, crash.who) {
                        (Envelope::ToAgent(i, _), Peer::Agent(j)) => *i == j,
                        (Envelope::ToEnv(_), Peer::Env) => true,
                        _ => false,
                    };
                }
                if to_crashed {
                    continue; // the message in flight to a crashed process dies with it
                }
                let Some(env) = self.inject_faults(env) else {
                    continue;
                };
                self.prefetch_upcoming();
                self.deliver(env)?;
            }
            let t = target;
            if self.env.completed() == t
                && self
                    .setup
                    .members
                    .iter()
                    .all(|&i| self.agents[i].completed() == t)
            {
                return Ok(());
            }
            rounds += 1;
            self.stats.recovery_rounds += 1;
            if rounds > MAX_RECOVERY_ROUNDS {
                let members = self.setup.members.iter().map(|&i| &self.agents[i]);
                return Err(match members.clone().find(|a| a.completed() != t) {
                    Some(a) => format!("iteration {t}: agent {} stalled after {MAX_RECOVERY_ROUNDS} rounds of resend requests: {}", a.id(), a.waiting_for()),
                    None => format!("iteration {t}: the environment stalled: {}", self.env.waiting_for()),
                });
            }
            stalls = if self.stats.taken == taken {
                stalls + 1
            } else {
                0
            };
            taken = self.stats.taken;
            self.request_resends(stalls >= 2);
        }
    }

    fn deliver(&mut self, env: Envelope) -> Result<(), String> {
        match env {
            Envelope::ToAgent(i, input) => {
                let input = self.carry_to_agent(input);
                let data = matches!(input, AgentInput::Observation(_) | AgentInput::Neighbour(_));
                let mut out = std::mem::take(&mut self.agent_out);
                self.agents[i]
                    .handle(input, &mut out)
                    .map_err(|e| e.to_string())?;
                if data && !out.iter().any(|o| matches!(o, AgentOutput::Dropped { .. })) {
                    self.stats.taken += 1;
                }
                for o in out.drain(..) {
                    match o {
                        AgentOutput::Act(action) => self
                            .queue
                            .push_back(Envelope::ToEnv(EnvInput::Action { from: i, action })),
                        AgentOutput::Send(m) => self
                            .queue
                            .push_back(Envelope::ToAgent(m.to, AgentInput::Neighbour(m))),
                        AgentOutput::Done(t) => {
                            if !self.crashes.is_empty() {
                                self.durable_agents[i] = self.agents[i].checkpoint();
                            }
                            if t < self.target {
                                let next = Envelope::ToAgent(i, AgentInput::Start(t + 1));
                                self.queue.push_back(next);
                            }
                        }
                        AgentOutput::Dropped { kind, reason } => {
                            self.note_drop(format!("agent {i}: {kind:?}: {reason}"))
                        }
                    }
                }
                self.agent_out = out;
            }
            Envelope::ToEnv(input) => {
                let input = self.carry_to_env(input);
                let data = matches!(input, EnvInput::Action { .. });
                let mut out = std::mem::take(&mut self.env_out);
                self.env.handle(input, &mut out)?;
                if data && !out.iter().any(|o| matches!(o, EnvOutput::Dropped { .. })) {
                    self.stats.taken += 1;
                }
                let mut k = 0;
                while k < out.len() {
                    let o = std::mem::replace(&mut out[k], EnvOutput::Done(0));
                    k += 1;
                    match o {
                        EnvOutput::Ask(q) => {
                            let Some(model) = &self.model else {
                                return Err(format!("the served environment asks for {}, but no model is set (InProcess::set_model; in-process commands need a built-in model)", q.describe()));
                            };
                            let reply = model(&q)?;
                            self.env.handle(EnvInput::Answer(reply), &mut out)?;
                        }
                        EnvOutput::Observe { to, obs } => self
                            .queue
                            .push_back(Envelope::ToAgent(to, AgentInput::Observation(obs))),
                        EnvOutput::Done(t) => {
                            if !self.crashes.is_empty() {
                                self.durable_env = self.env.checkpoint();
                            }
                            if t < self.target {
                                self.queue
                                    .push_back(Envelope::ToEnv(EnvInput::Start(t + 1)));
                            }
                        }
                        EnvOutput::Dropped { kind, reason } => {
                            self.note_drop(format!("env: {kind:?}: {reason}"))
                        }
                    }
                }
                out.clear();
                self.env_out = out;
            }
        }
        Ok(())
    }

    fn note_drop(&mut self, reason: String) {
        self.stats.dropped += 1;
        if self.stats.drop_reasons.len() < 16 {
            self.stats.drop_reasons.push(reason);
        }
    }
}
