//! The in-process runner's engine: N agent cores and the environment core connected by a
//! simulated network (a FIFO queue), carrying the same wire types as the real network.
//! Deterministic and IO-free; the `dscp run` command adds the clock, files and plots.

use crate::agent::{AgentCheckpoint, AgentCore, AgentInput, AgentOutput};
use crate::env_core::{EnvCore, EnvInput, EnvOutput};
use crate::params::Params;
use crate::scenario::Setup;
use crate::wire::{Action, NeighbourMsg, Observation};
use std::collections::VecDeque;
use std::sync::Arc;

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
    /// Copies injected by `set_duplicates`.
    pub duplicated: u64,
    pub drop_reasons: Vec<String>,
}

pub struct InProcess {
    setup: Arc<Setup>,
    agents: Vec<AgentCore>,
    env: EnvCore,
    queue: VecDeque<Envelope>,
    transport: Transport,
    /// Deliver in a seeded random order instead of FIFO.
    reorder: Option<crate::rng::Stream>,
    /// Deliver each message a second time with this probability (seeded fault injection).
    duplicates: Option<(f64, crate::rng::Stream)>,
    stats: SimStats,
    agent_out: Vec<AgentOutput>,
    env_out: Vec<EnvOutput>,
}

impl InProcess {
    pub fn new(setup: Arc<Setup>) -> InProcess {
        let agents = (0..setup.n())
            .map(|i| AgentCore::new(setup.clone(), i))
            .collect();
        InProcess::with_agents(setup.clone(), agents, EnvCore::new(setup))
    }

    /// Resumes from checkpoints taken at the same iteration boundary.
    pub fn restore(setup: Arc<Setup>, checkpoints: Vec<AgentCheckpoint>) -> InProcess {
        let completed = checkpoints.first().map_or(0, |c| c.completed);
        assert!(
            checkpoints.iter().all(|c| c.completed == completed),
            "checkpoints of one boundary"
        );
        let agents = checkpoints
            .into_iter()
            .map(|c| AgentCore::restore(setup.clone(), c))
            .collect();
        InProcess::with_agents(setup.clone(), agents, EnvCore::resume(setup, completed))
    }

    fn with_agents(setup: Arc<Setup>, agents: Vec<AgentCore>, env: EnvCore) -> InProcess {
        InProcess {
            setup,
            agents,
            env,
            queue: VecDeque::new(),
            transport: Transport::Direct,
            reorder: None,
            duplicates: None,
            stats: SimStats::default(),
            agent_out: Vec::new(),
            env_out: Vec::new(),
        }
    }

    pub fn set_transport(&mut self, transport: Transport) {
        self.transport = transport;
    }

    /// Deliver messages in a random order drawn from `seed` (None: FIFO). The cores must
    /// reach bit-identical results whatever the order.
    pub fn set_reorder(&mut self, seed: Option<u64>) {
        self.reorder = seed.map(|s| crate::rng::stream(s, crate::rng::Who::Graph, u64::MAX));
    }

    /// Fault injection: every message is delivered again with probability `p` (seeded).
    /// Duplicates must never change the result.
    pub fn set_duplicates(&mut self, p: f64, seed: u64) {
        self.duplicates = Some((
            p,
            crate::rng::stream(seed, crate::rng::Who::Graph, u64::MAX - 1),
        ));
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

    pub fn checkpoints(&self) -> Vec<AgentCheckpoint> {
        self.agents.iter().map(|a| a.checkpoint()).collect()
    }

    /// (1/N^2) sum_{i,j} ||theta-hat^i_j - theta_j|| for the estimates of the last iteration
    /// against `theta` (the true parameters at its start).
    pub fn estimation_error(&self, theta: &Params) -> f64 {
        crate::metrics::estimation_error(self.agents.iter().map(|a| a.estimates()), theta)
    }

    /// Runs the next iteration to completion over the simulated network.
    pub fn run_iteration(&mut self) -> Result<u64, String> {
        let t = self.completed() + 1;
        for i in 0..self.agents.len() {
            self.queue
                .push_back(Envelope::ToAgent(i, AgentInput::Start(t)));
        }
        self.queue.push_back(Envelope::ToEnv(EnvInput::Start(t)));
        while let Some(env) = self.next_message() {
            self.stats.messages += 1;
            let env = self.maybe_duplicate(env);
            match env {
                Envelope::ToAgent(i, input) => {
                    let input = self.carry_to_agent(input);
                    let mut out = std::mem::take(&mut self.agent_out);
                    self.agents[i]
                        .handle(input, &mut out)
                        .map_err(|e| e.to_string())?;
                    for o in out.drain(..) {
                        match o {
                            AgentOutput::Act(action) => self
                                .queue
                                .push_back(Envelope::ToEnv(EnvInput::Action { from: i, action })),
                            AgentOutput::Send(m) => self
                                .queue
                                .push_back(Envelope::ToAgent(m.to, AgentInput::Neighbour(m))),
                            AgentOutput::Done(_) => {}
                            AgentOutput::Dropped { kind, reason } => {
                                self.note_drop(format!("agent {i}: {kind:?}: {reason}"))
                            }
                        }
                    }
                    self.agent_out = out;
                }
                Envelope::ToEnv(input) => {
                    let input = self.carry_to_env(input);
                    let mut out = std::mem::take(&mut self.env_out);
                    self.env.handle(input, &mut out)?;
                    for o in out.drain(..) {
                        match o {
                            EnvOutput::Observe { to, obs } => self
                                .queue
                                .push_back(Envelope::ToAgent(to, AgentInput::Observation(obs))),
                            EnvOutput::Done(_) => {}
                            EnvOutput::Dropped { kind, reason } => {
                                self.note_drop(format!("env: {kind:?}: {reason}"))
                            }
                        }
                    }
                    self.env_out = out;
                }
            }
        }
        if self.env.completed() != t {
            return Err(format!(
                "iteration {t}: the environment's episode did not finish"
            ));
        }
        if let Some(a) = self.agents.iter().find(|a| a.completed() != t) {
            return Err(format!(
                "iteration {t}: agent {} stalled (last completed {})",
                a.id(),
                a.completed()
            ));
        }
        Ok(t)
    }

    /// With duplicate injection on, queues a copy of `env` (to be delivered later).
    fn maybe_duplicate(&mut self, env: Envelope) -> Envelope {
        if let Some((p, rng)) = &mut self.duplicates {
            use rand::Rng;
            // Only network messages are copied; Start is the driver's, not the network's.
            let copy = match &env {
                Envelope::ToAgent(_, AgentInput::Start(_))
                | Envelope::ToEnv(EnvInput::Start(_)) => None,
                Envelope::ToAgent(i, input) => Some(Envelope::ToAgent(*i, input.clone())),
                Envelope::ToEnv(input) => Some(Envelope::ToEnv(input.clone())),
            };
            if let Some(copy) = copy.filter(|_| rng.random::<f64>() < *p) {
                self.queue.push_back(copy);
                self.stats.duplicated += 1;
            }
        }
        env
    }

    fn next_message(&mut self) -> Option<Envelope> {
        match &mut self.reorder {
            None => self.queue.pop_front(),
            Some(rng) => {
                use rand::Rng;
                if self.queue.is_empty() {
                    return None;
                }
                let k = rng.random_range(0..self.queue.len());
                self.queue.swap_remove_back(k)
            }
        }
    }

    fn note_drop(&mut self, reason: String) {
        self.stats.dropped += 1;
        if self.stats.drop_reasons.len() < 16 {
            self.stats.drop_reasons.push(reason);
        }
    }

    fn carry_to_agent(&mut self, input: AgentInput) -> AgentInput {
        match (self.transport, input) {
            (Transport::Json, AgentInput::Observation(o)) => {
                AgentInput::Observation(self.roundtrip::<Observation>(&o))
            }
            (Transport::Json, AgentInput::Neighbour(m)) => {
                AgentInput::Neighbour(self.roundtrip::<NeighbourMsg>(&m))
            }
            (_, input) => input,
        }
    }

    fn carry_to_env(&mut self, input: EnvInput) -> EnvInput {
        match (self.transport, input) {
            (Transport::Json, EnvInput::Action { from, action }) => EnvInput::Action {
                from,
                action: self.roundtrip::<Action>(&action),
            },
            (_, input) => input,
        }
    }

    fn roundtrip<T: serde::Serialize + serde::de::DeserializeOwned>(&mut self, v: &T) -> T {
        let text = serde_json::to_string(v).expect("wire types serialise");
        self.stats.bytes += text.len() as u64;
        serde_json::from_str(&text).expect("wire types deserialise")
    }
}
