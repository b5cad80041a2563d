//! The environment core: a sans-IO state machine that owns the transition model and the
//! rewards, runs the episode of each iteration in lockstep with all agents, and sends each
//! agent only its own state and reward.
//!
//! Iteration t: draw T1, T2 and s_0 ~ rho from the env stream (seed, env, t); send every
//! agent its s_{i,0}; for tau = 0..=T1+T2, once all actions a_{i,tau} are in, compute
//! r_{i,tau} and s_{tau+1} and send each agent (s_{i,tau+1}, r_{i,tau}); after T1 + T2 the
//! observation says `done`.

use crate::agent::DropKind;
use crate::env::LocalPair;
use crate::estimator::{env_step, initial_states, Horizons};
use crate::rng::{self, Stream, Who};
use crate::scenario::Setup;
use crate::wire::{Action, Observation};
use std::sync::Arc;

#[derive(Clone, Debug, PartialEq)]
pub enum EnvInput {
    Start(u64),
    Action { from: usize, action: Action },
}

#[derive(Clone, Debug, PartialEq)]
pub enum EnvOutput {
    Observe {
        to: usize,
        obs: Observation,
    },
    /// The episode of iteration t is over.
    Done(u64),
    Dropped {
        kind: DropKind,
        reason: String,
    },
}

/// One lockstep step as the environment saw it (kept when tracing is on).
#[derive(Clone, Debug, PartialEq)]
pub struct StepRecord {
    pub states: Vec<usize>,
    pub actions: Vec<usize>,
    pub rewards: Vec<f64>,
}

struct Episode {
    t: u64,
    horizons: Horizons,
    step: u64,
    states: Vec<usize>,
    actions: Vec<Option<usize>>,
    pending: usize,
    rng: Stream,
}

pub struct EnvCore {
    setup: Arc<Setup>,
    completed: u64,
    episode: Option<Episode>,
    trace: Option<Vec<StepRecord>>,
    rewards: Vec<f64>,
    next: Vec<usize>,
    actions: Vec<usize>,
    local: Vec<LocalPair>,
}

impl EnvCore {
    pub fn new(setup: Arc<Setup>) -> EnvCore {
        EnvCore {
            setup,
            completed: 0,
            episode: None,
            trace: None,
            rewards: vec![],
            next: vec![],
            actions: vec![],
            local: vec![],
        }
    }

    /// Resumes after iteration `completed` (the env keeps no other state between iterations).
    pub fn resume(setup: Arc<Setup>, completed: u64) -> EnvCore {
        EnvCore {
            completed,
            ..EnvCore::new(setup)
        }
    }

    /// Keep every step of the current episode (for tests and audits).
    pub fn set_tracing(&mut self, on: bool) {
        self.trace = on.then(Vec::new);
    }

    /// The steps of the current (or last) episode, if tracing.
    pub fn trace(&self) -> Option<&[StepRecord]> {
        self.trace.as_deref()
    }

    pub fn completed(&self) -> u64 {
        self.completed
    }

    /// The horizons of the episode in progress.
    pub fn horizons(&self) -> Option<Horizons> {
        self.episode.as_ref().map(|e| e.horizons)
    }

    /// What the environment waits for, naming the agents (for timeout errors).
    pub fn waiting_for(&self) -> String {
        match &self.episode {
            None => format!("the start of iteration {} (idle)", self.completed + 1),
            Some(ep) => {
                let missing: Vec<usize> = ep
                    .actions
                    .iter()
                    .enumerate()
                    .filter(|(_, a)| a.is_none())
                    .map(|(i, _)| i)
                    .collect();
                format!(
                    "iteration {} step {}: actions of agents {missing:?}",
                    ep.t, ep.step
                )
            }
        }
    }

    pub fn handle(&mut self, input: EnvInput, out: &mut Vec<EnvOutput>) -> Result<(), String> {
        match input {
            EnvInput::Start(t) => self.start(t, out),
            EnvInput::Action { from, action } => {
                self.act(from, action, out);
                Ok(())
            }
        }
    }

    fn start(&mut self, t: u64, out: &mut Vec<EnvOutput>) -> Result<(), String> {
        if self.episode.is_some() || t != self.completed + 1 {
            return Err(format!(
                "env: Start({t}) but the last completed iteration is {}",
                self.completed
            ));
        }
        let env = &*self.setup.env;
        let mut rng = rng::stream(self.setup.spec.seed, Who::Env, t);
        let horizons = Horizons::draw(&mut rng, self.setup.gamma());
        let states = initial_states(env, &mut rng);
        let n = states.len();
        for (i, &s) in states.iter().enumerate() {
            out.push(EnvOutput::Observe {
                to: i,
                obs: obs(t, 0, s, None, horizons),
            });
        }
        if let Some(trace) = &mut self.trace {
            trace.clear();
        }
        self.episode = Some(Episode {
            t,
            horizons,
            step: 0,
            states,
            actions: vec![None; n],
            pending: n,
            rng,
        });
        Ok(())
    }

    fn act(&mut self, from: usize, a: Action, out: &mut Vec<EnvOutput>) {
        let n_actions = self.setup.env.n_actions();
        let Some(ep) = self.episode.as_mut() else {
            let kind = if a.iteration <= self.completed {
                DropKind::Stale
            } else {
                DropKind::Invalid
            };
            return out.push(EnvOutput::Dropped {
                kind,
                reason: format!(
                    "action of agent {from} for iteration {} while idle",
                    a.iteration
                ),
            });
        };
        if from >= ep.actions.len() {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Invalid,
                reason: format!("action from unknown agent {from}"),
            });
        }
        if a.iteration < ep.t || (a.iteration == ep.t && a.step < ep.step) {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Stale,
                reason: format!("old action of agent {from}"),
            });
        }
        if a.iteration != ep.t || a.step != ep.step {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Invalid,
                reason: format!(
                    "action of agent {from} for ({}, {}) while at ({}, {})",
                    a.iteration, a.step, ep.t, ep.step
                ),
            });
        }
        if a.action >= n_actions {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Invalid,
                reason: format!("action {} of agent {from} outside 0..{n_actions}", a.action),
            });
        }
        if ep.actions[from].is_some() {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Duplicate,
                reason: format!("action of agent {from} again"),
            });
        }
        ep.actions[from] = Some(a.action);
        ep.pending -= 1;
        if ep.pending == 0 {
            self.step(out);
        }
    }

    fn step(&mut self, out: &mut Vec<EnvOutput>) {
        let env = &*self.setup.env;
        let ep = self.episode.as_mut().expect("stepping inside an episode");
        self.actions.clear();
        self.actions
            .extend(ep.actions.iter().map(|a| a.expect("all actions in")));
        env_step(
            env,
            &ep.states,
            &self.actions,
            &mut ep.rng,
            &mut self.rewards,
            &mut self.next,
            &mut self.local,
        );
        if let Some(trace) = &mut self.trace {
            trace.push(StepRecord {
                states: ep.states.clone(),
                actions: self.actions.clone(),
                rewards: self.rewards.clone(),
            });
        }
        std::mem::swap(&mut ep.states, &mut self.next);
        ep.step += 1;
        let done = ep.step == ep.horizons.steps();
        for (i, &s) in ep.states.iter().enumerate() {
            let mut o = obs(ep.t, ep.step, s, Some(self.rewards[i]), ep.horizons);
            o.done = done;
            out.push(EnvOutput::Observe { to: i, obs: o });
        }
        ep.actions.iter_mut().for_each(|a| *a = None);
        ep.pending = ep.actions.len();
        if done {
            self.completed = ep.t;
            out.push(EnvOutput::Done(ep.t));
            self.episode = None;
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
    }
}
