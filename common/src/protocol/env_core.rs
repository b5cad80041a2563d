//! The environment core: a sans-IO state machine that owns the transition model and the
//! rewards, runs the episode of each iteration in lockstep with all agents, and sends each
//! agent only its own state and reward.
//!
//! Iteration t: draw T1, T2 and s_0 ~ rho from the env stream (seed, env, t); send every
//! agent its s_{i,0}; for tau = 0..=T1+T2, once all actions a_{i,tau} are in, compute
//! r_{i,tau} and s_{tau+1} and send each agent (s_{i,tau+1}, r_{i,tau}); after T1 + T2 the
//! observation says `done`.

use crate::learn::estimator::{env_step, initial_states, Horizons};
use crate::model::env::LocalPair;
use crate::model::rng::{self, Stream, Who};
use crate::protocol::agent::DropKind;
use crate::protocol::scenario::Setup;
use crate::protocol::served::{check_reply, ModelQuery, ModelReply};
use crate::protocol::wire::{Action, Observation, Want, Wanted};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

mod sent_obs;
use sent_obs::SentObs;

#[derive(Clone, Debug, PartialEq)]
pub enum EnvInput {
    Start(u64),
    Action {
        from: usize,
        action: Action,
    },
    /// Agent `to` asks again for its observations of iteration `since` and later (loss
    /// recovery, or it restarted). The core holds those of the episode in progress and of the
    /// last completed one.
    Resend {
        to: usize,
        since: u64,
    },
    /// Agent `to` asks for the observation it misses (a targeted resend request); it gets that
    /// one and any sent after it in the same episode.
    Want {
        to: usize,
        want: Want,
    },
    /// A served model's answer to the last `EnvOutput::Ask` (the shell asks, `served`).
    Answer(ModelReply),
}

/// The durable state at an episode boundary: the last completed iteration and the actions of
/// its episode, from which `EnvCore::restore` replays that episode exactly (so that the
/// restarted env can answer `Resend` for it).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvCheckpoint {
    pub completed: u64,
    /// actions[tau][i] = a_{i,tau} of the episode of iteration `completed`.
    pub actions: Vec<Vec<usize>>,
    /// With a served model: what it answered in that episode (a replay would need the model),
    /// as sent: states[k * N + i] = s_{i,k}, rewards[k * N + i] = r_{i,k}.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub answered: Option<Answered>,
}

/// A served model's answers of one episode (part of `EnvCheckpoint`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Answered {
    pub states: Vec<usize>,
    pub rewards: Vec<f64>,
    /// A model that answers feature vectors: features[(k * N + i) * F + f] = phi_i(s_{i,k})_f
    /// (its `states` are then 0).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub features: Vec<f64>,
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
    /// Ask the served model this (the shell answers with `EnvInput::Answer`).
    /// Boxed: a query is 208 bytes, an observation 64, and every step pushes N outputs.
    Ask(Box<ModelQuery>),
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
    /// Every step's actions so far, for the checkpoint.
    taken: Vec<Vec<usize>>,
    /// The observations sent in this episode (for `Resend`).
    sent: SentObs,
    /// Actions for later steps of this episode, (step, agent) -> action: after a restart the
    /// agents resend all their actions of the episode at once.
    early: std::collections::BTreeMap<(u64, usize), usize>,
    /// The question to a served model that this episode waits on.
    asked: Option<ModelQuery>,
}

pub struct EnvCore {
    setup: Arc<Setup>,
    completed: u64,
    episode: Option<Episode>,
    trace: Option<Vec<StepRecord>>,
    rewards: Vec<f64>,
    next: Vec<usize>,
    /// phi_i(s_{i,tau+1}) answered by a model that answers feature vectors (else empty).
    features: Vec<Vec<f64>>,
    actions: Vec<usize>,
    local: Vec<LocalPair>,
    /// The episode of iteration `completed`: its actions and what each agent was sent.
    last_taken: Vec<Vec<usize>>,
    last_sent: SentObs,
    /// The buffers of the episode before, for reuse.
    spare_sent: SentObs,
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
            features: vec![],
            actions: vec![],
            local: vec![],
            last_taken: vec![],
            last_sent: SentObs::default(),
            spare_sent: SentObs::default(),
        }
    }

    /// Resumes from a checkpoint, replaying the last completed episode from its recorded
    /// actions (the keyed stream makes the replay exact).
    pub fn restore(setup: Arc<Setup>, c: &EnvCheckpoint) -> Result<EnvCore, String> {
        if c.completed == 0 {
            return Ok(EnvCore::new(setup));
        }
        let n = setup.n();
        if let Some(answered) = &c.answered {
            return EnvCore::restore_answered(setup, c, answered);
        }
        if setup.env.served().is_some() {
            return Err("the checkpoint holds no model answers (field `answered`), which a served model's run needs".into());
        }
        let mut env = EnvCore::resume(setup, c.completed - 1);
        let mut out = Vec::new();
        env.start(c.completed, &mut out)?;
        let steps = env.horizons().map_or(0, |h| h.steps()) as usize;
        if c.actions.len() != steps {
            return Err(format!(
                "the checkpoint holds {} steps of iteration {}, whose episode has {steps}",
                c.actions.len(),
                c.completed
            ));
        }
        for (step, actions) in c.actions.iter().enumerate() {
            // Fewer: taken before the universe grew (the ids beyond were no members then).
            let short = actions.len() < n && env.setup.members.iter().all(|&i| i < actions.len());
            if actions.len() != n && !short {
                return Err(format!(
                    "the checkpoint's step {step} has {} actions, expected {n}",
                    actions.len()
                ));
            }
            // Ids that are not members of the epoch acted 0 unasked (`no_actions`).
            for (from, &action) in actions.iter().enumerate() {
                if !env.setup.is_member(from) {
                    continue;
                }
                let a = Action {
                    iteration: c.completed,
                    step: step as u64,
                    action,
                };
                env.act(from, a, &mut out);
            }
        }
        if let Some(EnvOutput::Dropped { reason, .. }) =
            out.iter().find(|o| matches!(o, EnvOutput::Dropped { .. }))
        {
            return Err(format!("the checkpoint's actions do not replay: {reason}"));
        }
        if env.completed != c.completed {
            return Err(format!(
                "the checkpoint's actions do not complete iteration {}",
                c.completed
            ));
        }
        Ok(env)
    }

    /// A served model's episode is restored from its recorded answers, not replayed.
    fn restore_answered(
        setup: Arc<Setup>,
        c: &EnvCheckpoint,
        answered: &Answered,
    ) -> Result<EnvCore, String> {
        if setup.env.served().is_none() {
            return Err("field `answered`: model answers, but this environment is built in".into());
        }
        let n = setup.n();
        let (_, horizons) = episode_stream(&setup, c.completed);
        let steps = horizons.steps() as usize;
        if c.actions.len() != steps || c.actions.iter().any(|a| a.len() != n) {
            return Err(format!(
                "field `actions`: iteration {}'s episode has {steps} steps of {n} actions",
                c.completed
            ));
        }
        let f = served_features(&setup);
        if answered.features.len() != (steps + 1) * n * f {
            return Err(format!(
                "field `answered.features`: {} values, expected {} ({} steps of {n} agents' vectors of F = {f})",
                answered.features.len(),
                (steps + 1) * n * f,
                steps + 1
            ));
        }
        if answered.states.len() != (steps + 1) * n || answered.rewards.len() != steps * n {
            return Err(format!(
                "field `answered`: {} states and {} rewards, expected {} and {} (iteration {}, {steps} steps of {n} agents)",
                answered.states.len(),
                answered.rewards.len(),
                (steps + 1) * n,
                steps * n,
                c.completed
            ));
        }
        let mut env = EnvCore::resume(setup, c.completed);
        env.last_taken = c.actions.clone();
        env.last_sent = SentObs {
            t: c.completed,
            horizons: Some(horizons),
            n,
            states: answered.states.clone(),
            rewards: answered.rewards.clone(),
            f,
            features: answered.features.clone(),
            members: env.setup.members.clone(),
        };
        Ok(env)
    }

    /// The durable state (meaningful between episodes; an episode in progress is replayed
    /// after a restart from the one before).
    pub fn checkpoint(&self) -> EnvCheckpoint {
        let served = self.setup.env.served().is_some() && self.completed > 0;
        EnvCheckpoint {
            completed: self.completed,
            actions: self.last_taken.clone(),
            answered: served.then(|| Answered {
                states: self.last_sent.states.clone(),
                rewards: self.last_sent.rewards.clone(),
                features: self.last_sent.features.clone(),
            }),
        }
    }

    /// G_t = sum_{tau=0}^{T1} (1/N) sum_i r_{i,tau} of the last completed episode: an unbiased
    /// sample of J of the policies acted on, since P(T1 >= tau) = gamma^tau (the Monte Carlo
    /// J of `metrics::ReturnWindow`). N and i range over the members of the episode's epoch
    /// (ids that are not members are not in the problem). None before the first episode.
    pub fn last_return(&self) -> Option<f64> {
        let sent = &self.last_sent;
        let h = sent.horizons.filter(|_| self.completed > 0)?;
        let n = sent.n.max(1);
        let members = &self.setup.members;
        Some(
            (0..=h.t1 as usize)
                .map(|tau| {
                    let r = &sent.rewards[tau * n..(tau + 1) * n];
                    members.iter().map(|&i| r[i]).sum::<f64>() / members.len().max(1) as f64
                })
                .sum(),
        )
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

    /// True between episodes.
    pub fn is_idle(&self) -> bool {
        self.episode.is_none()
    }

    /// The horizons of the episode in progress.
    pub fn horizons(&self) -> Option<Horizons> {
        self.episode.as_ref().map(|e| e.horizons)
    }

    /// The actions the environment waits for and from whom (None when idle): what a
    /// targeted resend request asks for.
    pub fn wanted(&self) -> Option<Want> {
        let ep = self.episode.as_ref().filter(|ep| ep.asked.is_none())?;
        Some(Want {
            iteration: ep.t,
            what: Wanted::Action { step: ep.step },
            from: (0..ep.actions.len())
                .filter(|&i| ep.actions[i].is_none())
                .collect(),
        })
    }

    /// What the environment waits for, naming the agents (for timeout errors).
    pub fn waiting_for(&self) -> String {
        if let Some(q) = self.episode.as_ref().and_then(|ep| ep.asked.as_ref()) {
            return format!("the model's answer to {}", q.describe());
        }
        match self.wanted() {
            Some(want) => want.to_string(),
            None => format!("the start of iteration {} (idle)", self.completed + 1),
        }
    }

    pub fn handle(&mut self, input: EnvInput, out: &mut Vec<EnvOutput>) -> Result<(), String> {
        match input {
            EnvInput::Start(t) => self.start(t, out),
            EnvInput::Action { from, action } => {
                self.act(from, action, out);
                Ok(())
            }
            EnvInput::Resend { to, since } => {
                self.resend(to, since, out);
                Ok(())
            }
            EnvInput::Want { to, want } => {
                // The observation asked for and those after it: in a live episode that is the
                // one (the env is never ahead of an agent's action), but an agent that restarted
                // behind a completed episode gets the rest of it at once instead of one step
                // per resend timeout (which outlasted --patience on long episodes).
                if let Wanted::Observation { step } = want.what {
                    for sent in self.held().filter(|s| s.t == want.iteration) {
                        sent.resend(to, step, out);
                    }
                }
                Ok(())
            }
            EnvInput::Answer(reply) => self.answer(reply, out),
        }
    }

    /// The observations of the last completed episode and of the one in progress.
    fn held(&self) -> impl Iterator<Item = &SentObs> {
        (self.completed > 0)
            .then_some(&self.last_sent)
            .into_iter()
            .chain(self.episode.as_ref().map(|ep| &ep.sent))
    }

    fn resend(&self, to: usize, since: u64, out: &mut Vec<EnvOutput>) {
        let before = out.len();
        if to < self.setup.n() && self.setup.is_member(to) {
            for sent in self.held().filter(|s| s.t >= since) {
                sent.resend(to, 0, out);
            }
            return;
        }
        // A leaver may still be finishing the last iteration of its old epoch (under message
        // loss) when the env has switched to the new one: that episode stays answerable (to
        // its members only: the other ids' columns are placeholders).
        if self.completed > 0 && since <= self.completed && self.last_sent.members.contains(&to) {
            self.last_sent.resend(to, 0, out);
        }
        if out.len() == before {
            // An id of the run that is no member now (gone, waiting to join or to come back:
            // a restarted one asks for everything once) has nothing held for it; an id
            // outside the run is invalid.
            let (kind, what) = match to < self.setup.n() {
                true => (DropKind::Stale, "not a member of the epoch in flight"),
                false => (DropKind::Invalid, "not in the run"),
            };
            out.push(EnvOutput::Dropped {
                kind,
                reason: format!("resend request from agent {to}, which is {what}"),
            });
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
        let (mut rng, horizons) = episode_stream(&self.setup, t);
        let n = self.setup.n();
        // A served model is asked for s_0 ~ rho; a built-in one draws it here.
        let epoch = env.served().and_then(|_| self.setup.changed_epoch());
        let asked = env.served().map(|m| ModelQuery {
            iteration: t,
            step: 0,
            states: vec![],
            actions: vec![],
            uniforms: peek_uniforms(&rng, m.uniforms()),
            universe: epoch.as_ref().map(|_| n),
            epoch,
        });
        let states = match asked {
            Some(_) => vec![],
            None => initial_states(env, &mut rng),
        };
        // The buffers of the episode before the last are reused; the last stays answerable.
        let mut sent = std::mem::take(&mut self.spare_sent);
        sent.clear(
            t,
            horizons,
            (n, &self.setup.members),
            served_features(&self.setup),
        );
        match &asked {
            Some(q) => out.push(EnvOutput::Ask(Box::new(q.clone()))),
            None => sent.send_step(&states, None, &[], &self.setup.members, out),
        }
        if let Some(trace) = &mut self.trace {
            trace.clear();
        }
        self.episode = Some(Episode {
            t,
            horizons,
            step: 0,
            states,
            actions: no_actions(&self.setup),
            pending: self.setup.n_members(),
            rng,
            taken: Vec::new(),
            sent,
            early: Default::default(),
            asked,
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
        // An old action first (a copy from an agent that has left since is harmless).
        if a.iteration < ep.t || (a.iteration == ep.t && a.step < ep.step) {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Stale,
                reason: format!("old action of agent {from}"),
            });
        }
        if !self.setup.is_member(from) {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Invalid,
                reason: format!(
                    "action from agent {from}, which is not a member of the epoch of iteration {}",
                    self.setup.first
                ),
            });
        }
        if a.action >= n_actions {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Invalid,
                reason: format!("action {} of agent {from} outside 0..{n_actions}", a.action),
            });
        }
        if !self.setup.policy.is_valid(from, a.action) {
            return out.push(EnvOutput::Dropped {
                kind: DropKind::Invalid,
                reason: format!(
                    "action {} of agent {from} is not one of its valid actions",
                    a.action
                ),
            });
        }
        // Actions of later steps wait; while s_0 is being asked for, so do those of step 0.
        let filing = match &ep.asked {
            Some(q) if q.is_reset() => ep.step,
            _ => ep.step + 1,
        };
        if a.iteration == ep.t
            && a.step >= filing
            && a.step <= ep.horizons.steps()
            && a.action < n_actions
        {
            if ep.early.insert((a.step, from), a.action).is_some() {
                return out.push(EnvOutput::Dropped {
                    kind: DropKind::Duplicate,
                    reason: format!("action of agent {from} for step {} again", a.step),
                });
            }
            return;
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

    /// Files the actions that came early for the step now open.
    fn drain_early(&mut self, out: &mut Vec<EnvOutput>) {
        let Some(ep) = self.episode.as_mut() else {
            return;
        };
        let step = ep.step;
        let ready: Vec<(usize, usize)> = ep
            .early
            .range((step, 0)..(step + 1, 0))
            .map(|(&(_, from), &action)| (from, action))
            .collect();
        if ready.is_empty() {
            return;
        }
        ep.early.retain(|&(s, _), _| s > step);
        let t = ep.t;
        for (from, action) in ready {
            let action = Action {
                iteration: t,
                step,
                action,
            };
            self.act(from, action, out);
        }
    }

    fn step(&mut self, out: &mut Vec<EnvOutput>) {
        let env = &*self.setup.env;
        let ep = self.episode.as_mut().expect("stepping inside an episode");
        self.actions.clear();
        self.actions
            .extend(ep.actions.iter().map(|a| a.expect("all actions in")));
        if let Some(m) = env.served() {
            let epoch = self.setup.changed_epoch();
            let q = ModelQuery {
                iteration: ep.t,
                step: ep.step,
                // A model that answers feature vectors holds its states.
                states: match m.n_features() {
                    None => ep.states.clone(),
                    Some(_) => vec![],
                },
                actions: self.actions.clone(),
                uniforms: peek_uniforms(&ep.rng, m.uniforms()),
                universe: epoch.as_ref().map(|_| self.setup.n()),
                epoch,
            };
            ep.asked = Some(q.clone());
            return out.push(EnvOutput::Ask(Box::new(q)));
        }
        env_step(
            env,
            &ep.states,
            &self.actions,
            &mut ep.rng,
            &mut self.rewards,
            &mut self.next,
            &mut self.local,
        );
        self.advance(out);
    }

    /// A served model's answer: checked against the question, the stream advanced by the
    /// uniforms it used, then the step goes on as with a built-in model.
    fn answer(&mut self, r: ModelReply, out: &mut Vec<EnvOutput>) -> Result<(), String> {
        let Some(m) = self.setup.env.served() else {
            return Err("an answer from a model, but this environment is built in".into());
        };
        let Some(ep) = self.episode.as_mut() else {
            return Err("a model's answer while no episode runs".into());
        };
        let Some(q) = ep.asked.take() else {
            return Err(format!(
                "a model's answer in iteration {} step {} that nobody asked for",
                ep.t, ep.step
            ));
        };
        if let Err(e) = check_reply(m, &q, &r) {
            ep.asked = Some(q);
            return Err(e);
        }
        for _ in 0..r.used {
            ep.rng.random::<f64>();
        }
        // A model that answers feature vectors sends no states: they stay 0 here.
        let next = match m.n_features() {
            None => r.next,
            Some(_) => vec![0; self.setup.n()],
        };
        if q.is_reset() {
            ep.states = next;
            let members = &self.setup.members;
            ep.sent
                .send_step(&ep.states, None, &r.features, members, out);
            self.drain_early(out);
        } else {
            self.rewards = r.rewards;
            self.next = next;
            self.features = r.features;
            self.advance(out);
        }
        Ok(())
    }

    /// After step tau's rewards and next states are known: record, send, open step tau + 1.
    fn advance(&mut self, out: &mut Vec<EnvOutput>) {
        let ep = self.episode.as_mut().expect("stepping inside an episode");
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
        ep.sent.send_step(
            &ep.states,
            Some(&self.rewards),
            &self.features,
            &self.setup.members,
            out,
        );
        ep.taken.push(self.actions.clone());
        if self.setup.n_members() == ep.actions.len() {
            ep.actions.iter_mut().for_each(|a| *a = None);
        } else {
            ep.actions = no_actions(&self.setup);
        }
        ep.pending = self.setup.n_members();
        if done {
            self.completed = ep.t;
            out.push(EnvOutput::Done(ep.t));
            let ep = self.episode.take().expect("in an episode");
            self.last_taken = ep.taken;
            self.spare_sent = std::mem::replace(&mut self.last_sent, ep.sent);
        } else {
            self.drain_early(out);
        }
    }
}

/// The actions of a step before any came in: none for members; ids that are not members of
/// the epoch stay (action 0) without being asked (nothing reads their state: they are
/// isolated in the epoch's graph).
fn no_actions(setup: &Setup) -> Vec<Option<usize>> {
    let mut a = vec![Some(0); setup.n()];
    for &i in &setup.members {
        a[i] = None;
    }
    a
}

impl EnvCore {
    /// Switches to the setup of the next membership epoch, at the boundary before its first
    /// iteration (the env is idle, having completed iteration `first - 1`).
    pub fn switch_epoch(&mut self, setup: Arc<Setup>) -> Result<(), String> {
        if self.episode.is_some() || self.completed + 1 != setup.first {
            return Err(format!(
                "env: the epoch of iteration {} begins after iteration {}, but the env has \
                 completed {} and is {}in an episode",
                setup.first,
                setup.first.saturating_sub(1),
                self.completed,
                if self.episode.is_some() { "" } else { "not " }
            ));
        }
        // The universe may grow (a new id joins); ids are never taken away.
        if setup.n() < self.setup.n() {
            return Err(format!(
                "env: an epoch over {} ids after one over {}",
                setup.n(),
                self.setup.n()
            ));
        }
        self.setup = setup;
        Ok(())
    }

    pub fn setup(&self) -> &Arc<Setup> {
        &self.setup
    }
}

/// F of a served model that answers feature vectors, else 0.
fn served_features(setup: &Setup) -> usize {
    setup.env.served().and_then(|m| m.n_features()).unwrap_or(0)
}

/// The next `k` uniforms of the stream, without consuming them (a served model says how many
/// it used).
fn peek_uniforms(rng: &Stream, k: usize) -> Vec<f64> {
    let mut ahead = rng.clone();
    (0..k).map(|_| ahead.random::<f64>()).collect()
}

/// The env stream of iteration t with its first draws, the horizons (T1, T2), taken: the
/// episode's length T1 + T2 + 1 is known from the seed alone (used to count environment
/// steps).
pub fn episode_stream(setup: &Setup, t: u64) -> (rng::Stream, Horizons) {
    let mut rng = rng::stream(setup.spec.seed, Who::Env, t);
    let horizons = Horizons::draw(&mut rng, setup.gamma());
    (rng, horizons)
}
