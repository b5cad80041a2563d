//! What goes wrong in the simulated run, seeded: messages lost, copied or delayed on the
//! network, and processes that crash and restart from their last durable checkpoint as
//! their deployed processes would (under the epoch of the iteration they completed, then
//! switched at each boundary since).

use super::{Envelope, InProcess};
use crate::protocol::agent::{AgentCheckpoint, AgentCore, AgentInput};
use crate::protocol::env_core::{EnvCore, EnvInput};
use crate::protocol::scenario::Setup;
use crate::protocol::wire::Peer;
use std::sync::Arc;

/// Seeded message faults: each network message is lost, duplicated or delayed (put back
/// behind everything queued) with these probabilities.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Faults {
    pub drop: f64,
    pub duplicate: f64,
    pub delay: f64,
    pub seed: u64,
}

/// A crash: after `after_messages` deliveries in total, `who` dies (its in-flight input is
/// lost) and restarts from its last checkpoint. Crashes with the same `after_messages` happen
/// at once.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Crash {
    pub after_messages: u64,
    pub who: Peer,
}

impl InProcess {
    /// With faults on: the message may be lost (None), copied (the copy is queued), or put
    /// back behind everything queued (None now, delivered later).
    pub(super) fn inject_faults(&mut self, env: Envelope) -> Option<Envelope> {
        let Some((f, rng)) = &mut self.faults else {
            return Some(env);
        };
        use rand::Rng;
        // Start is the driver's, not the network's.
        if matches!(
            env,
            Envelope::ToAgent(_, AgentInput::Start(_)) | Envelope::ToEnv(EnvInput::Start(_))
        ) {
            return Some(env);
        }
        let (drop, dup, delay) = (
            rng.random::<f64>(),
            rng.random::<f64>(),
            rng.random::<f64>(),
        );
        if drop < f.drop {
            self.stats.lost += 1;
            return None;
        }
        if delay < f.delay {
            self.stats.delayed += 1;
            self.queue.push_back(env);
            return None;
        }
        if dup < f.duplicate {
            let copy = match &env {
                Envelope::ToAgent(i, input) => Envelope::ToAgent(*i, input.clone()),
                Envelope::ToEnv(input) => Envelope::ToEnv(input.clone()),
            };
            self.queue.push_back(copy);
            self.stats.duplicated += 1;
        }
        Some(env)
    }

    /// `who` dies and restarts from its last checkpoint, then asks its peers to resend.
    pub(super) fn crash(&mut self, who: Peer) -> Result<(), String> {
        let t = self.target;
        self.stats.restarts += 1;
        self.queue.retain(|e| match (e, who) {
            (Envelope::ToAgent(i, _), Peer::Agent(j)) => *i != j,
            (Envelope::ToEnv(_), Peer::Env) => false,
            _ => true,
        });
        match who {
            Peer::Agent(i) => {
                let c = self.durable_agents[i].clone();
                self.agents[i] = self.restart_agent(c)?;
                if self.epochs.is_some() && !self.setup.is_member(i) {
                    return Ok(()); // gone or not joined yet: its process is not running
                }
                let since = self.agents[i].completed() + 1;
                if since <= t {
                    self.queue
                        .push_back(Envelope::ToAgent(i, AgentInput::Start(since)));
                }
                self.ask_resend(i, since);
            }
            Peer::Env => {
                let mut env =
                    EnvCore::restore(self.epoch_of(self.durable_env.completed), &self.durable_env)?;
                for e in self.epochs_after(env.completed()) {
                    env.switch_epoch(e)?;
                }
                self.env = env;
                let since = self.env.completed() + 1;
                if since <= t {
                    self.queue
                        .push_back(Envelope::ToEnv(EnvInput::Start(since)));
                }
                for k in 0..self.setup.members.len() {
                    let i = self.setup.members[k];
                    let ask = AgentInput::Resend {
                        to: Peer::Env,
                        since,
                    };
                    self.queue.push_back(Envelope::ToAgent(i, ask));
                }
            }
        }
        Ok(())
    }

    /// The setup under which iteration `t` ran (the first epoch's for t = 0).
    fn epoch_of(&self, t: u64) -> Arc<Setup> {
        self.epochs
            .as_ref()
            .map_or(&self.setup, |e| e.at(t))
            .clone()
    }

    /// The epochs that began after iteration `t`, up to the current one, in order.
    fn epochs_after(&self, t: u64) -> Vec<Arc<Setup>> {
        let now = self.setup.first;
        self.epochs
            .as_ref()
            .map_or(vec![], |e| e.begun_between(t, now).cloned().collect())
    }

    /// Agent `c.id` restarted from its last checkpoint as its process would be: restored
    /// under the epoch of the iteration it completed, then switched at each boundary since.
    /// A joiner that has completed no iteration yet starts again as it joined.
    pub(super) fn restart_agent(&self, c: AgentCheckpoint) -> Result<AgentCore, String> {
        let (i, then) = (c.id, self.epoch_of(c.completed));
        if !then.is_member(i) && self.setup.is_member(i) {
            return AgentCore::join(self.setup.clone(), i, None);
        }
        let mut core = AgentCore::restore(then, c)?;
        for e in self.epochs_after(core.completed()) {
            if e.is_member(i) {
                core.switch_epoch(e)?;
            }
        }
        Ok(core)
    }
}
