//! What reaches an agent and what it becomes: the subscriptions' sources, and the decoding of
//! each delivery (from the wire or from the agents of its host) into a core input, a rejection
//! named with its key and reason, or an answer given here (the telemetry and status the env
//! asks for again).

use crate::delivery::{Admit, Delivery};
use crate::Agent;
use common::protocol::agent::{AgentInput, DropKind};
use common::protocol::wire::{
    Control, ControlKind, NeighbourMsg, Observation, Peer, Resend, Status, Wanted,
};
use net::codec::{agent_name, decode, decode_gen};
use net::keys::Member;
use net::session::Incoming;
use zenoh::sample::SampleKind;

/// The sources of the subscriptions (`Incoming::source`).
pub(crate) const OBS: usize = 0;
pub(crate) const EDGE: usize = 1;
pub(crate) const CTL: usize = 2;
pub(crate) const ENV_ALIVE: usize = 3;
pub(crate) const RESEND: usize = 4;

impl Agent {
    pub(crate) fn control(&mut self, m: &Incoming) -> Option<Control> {
        match decode::<Control>(&m.key, &m.payload, &self.run, "env") {
            Ok(c) => Some(c),
            Err(e) => {
                self.reject(&e);
                None
            }
        }
    }

    /// Turns a delivery into a core input (None: dropped, held for later, or handled here).
    pub(crate) async fn input(
        &mut self,
        d: Delivery,
        hash: &str,
    ) -> Result<Option<AgentInput>, String> {
        self.copy = false;
        let m = match d {
            Delivery::Wire(m) => m,
            Delivery::Edge { msg, copy, gen } => {
                self.copy = copy;
                let t = msg.iteration;
                let label = || {
                    format!(
                        "edge/{}/{}/{} (in memory)",
                        msg.from,
                        msg.to,
                        msg.body.kind()
                    )
                };
                return Ok(match self.admit(gen, t, &label) {
                    Admit::Yes => Some(AgentInput::Neighbour(msg)),
                    Admit::Later => {
                        self.hold(Delivery::Edge { msg, copy, gen });
                        None
                    }
                    Admit::No => None,
                });
            }
            Delivery::Resend { to, ask } => return self.resend_input(to, ask).await,
            Delivery::Obs { obs, copy, gen } => {
                self.copy = copy;
                let t = obs.iteration;
                let label = || format!("observation of step {} in a host batch", obs.step);
                return Ok(match self.admit(gen, t, &label) {
                    Admit::Yes => Some(AgentInput::Observation(obs)),
                    Admit::Later => {
                        self.hold(Delivery::Obs { obs, copy, gen });
                        None
                    }
                    Admit::No => None,
                });
            }
        };
        match m.source {
            OBS => match decode_gen::<Observation>(&m.key, &m.payload, &self.run, "env") {
                Ok((o, copy, gen)) => {
                    self.copy = copy;
                    Ok(self.if_current(m, gen, o.iteration, AgentInput::Observation(o)))
                }
                Err(e) => Ok(self.reject(&e)),
            },
            EDGE => {
                let chunks = self.keys.chunks(&m.key).unwrap_or_default();
                let (from, to, kind) = match chunks.as_slice() {
                    ["edge", from, to, kind] => (from.parse::<usize>().ok(), to.parse::<usize>().ok(), *kind),
                    _ => (None, None, ""),
                };
                let Some(from) = from else { return Ok(self.reject(&format!("key {}: not an edge key", m.key))) };
                match decode_gen::<NeighbourMsg>(&m.key, &m.payload, &self.run, &agent_name(from)) {
                    Ok((msg, copy, gen)) if msg.from == from && Some(msg.to) == to && msg.body.kind() == kind => {
                        self.copy = copy;
                        let t = msg.iteration;
                        Ok(self.if_current(m, gen, t, AgentInput::Neighbour(msg)))
                    }
                    Ok(_) => Ok(self.reject(&format!("key {}: the message's sender, receiver or kind differs from its key", m.key))),
                    Err(e) => Ok(self.reject(&e)),
                }
            }
            RESEND => {
                let chunks = self.keys.chunks(&m.key).unwrap_or_default();
                let to = match chunks.as_slice() {
                    ["resend", "env"] => Some(Peer::Env),
                    ["resend", l] => l.parse().ok().map(Peer::Agent),
                    _ => None,
                };
                let Some(to) = to else { return Ok(self.reject(&format!("key {}: not a resend key", m.key))) };
                let sender = match to {
                    Peer::Env => "env".to_string(),
                    Peer::Agent(l) => agent_name(l),
                };
                let ask = match decode::<Resend>(&m.key, &m.payload, &self.run, &sender) {
                    Ok(a) => a,
                    Err(e) => return Ok(self.reject(&e)),
                };
                self.resend_input(to, ask).await
            }
            CTL => match self.control(&m) {
                // Say what this agent itself waited for: after a stall, that names who held it up.
                Some(c) if c.kind == ControlKind::Abort => Err(format!("the env-server aborted the run: {}; agent {} was waiting for {}", c.reason.unwrap_or_default(), self.id, self.core.waiting_for())),
                Some(c) if c.kind == ControlKind::Stop && self.finished => {
                    self.stopped = true;
                    Ok(None)
                }
                Some(c) if c.kind == ControlKind::Members => {
                    if c.decisions.len() > self.decisions.len() {
                        self.announced = Some(c.decisions);
                    }
                    if c.released.contains(&self.id) {
                        self.released = true;
                    }
                    Ok(None)
                }
                _ => Ok(None),
            },
            ENV_ALIVE => match (m.kind, self.keys.member(&m.key)) {
                (SampleKind::Delete, _) => {
                    self.env_alive = false;
                    tracing::warn!("{}: the env-server left (its liveliness token is gone); waiting for it to come back", self.me);
                    Ok(None)
                }
                (SampleKind::Put, Ok(Member::Env { hash: h, .. })) if h != hash => {
                    Err(format!("the env-server runs scenario hash {h}, this agent {hash}: start every process with the same scenario and overrides"))
                }
                (SampleKind::Put, _) => {
                    self.env_alive = true;
                    Ok(None)
                }
            },
            _ => Ok(None),
        }
    }

    /// A peer's resend request (decoded): a targeted one (`want`) for the core, after asking
    /// the env for a lost observation it implies; one for everything since an iteration also
    /// answered here with the telemetry and status the env may lack.
    pub(crate) async fn resend_input(
        &mut self,
        to: Peer,
        ask: Resend,
    ) -> Result<Option<AgentInput>, String> {
        if let (Peer::Agent(l), None) = (to, &ask.want) {
            // A request on l's resend key is heard by every agent that neighbours l in some
            // epoch (the subscriptions); one that neighbours it neither now nor in an
            // iteration still held (their edge was removed at a boundary) has nothing for it.
            let left = self
                .left_core
                .as_ref()
                .is_some_and(|c| c.is_or_was_neighbour(l));
            if !self.core.is_or_was_neighbour(l) && !left {
                let why = format!(
                    "resend request from agent {l}, a neighbour of {} in another epoch only",
                    self.id
                );
                self.note_drop(DropKind::Stale, &why);
                return Ok(None);
            }
        }
        match ask.want {
            Some(want) => {
                // The env waits for our action of a step, so it has sent every agent the
                // observations up to that step; if we still wait for one of them, it was
                // lost on its way here. Ask for it now (the env's timeout for actions is
                // short; ours for observations is a backstop) instead of at our own. (Of a
                // later step or iteration: the observation that ends an episode is awaited
                // by no action of it, but by the next iteration's first.)
                let lost_obs = self.core.wanted().filter(|w| {
                    to == Peer::Env
                        && want.from.contains(&self.id)
                        && matches!((w.what, want.what), (Wanted::Observation { step: a }, Wanted::Action { step: b })
                            if (w.iteration, a) <= (want.iteration, b))
                });
                if lost_obs.is_some() {
                    self.request_resend(lost_obs).await?;
                }
                Ok(Some(AgentInput::Want { to, want }))
            }
            None => {
                if to == Peer::Env {
                    self.resend_to_env(ask.since).await?;
                }
                Ok(Some(AgentInput::Resend {
                    to,
                    since: ask.since,
                }))
            }
        }
    }

    /// The env asked again: the telemetry and final status it may have missed (the core
    /// answers for the actions).
    pub(crate) async fn resend_to_env(&mut self, since: u64) -> Result<(), String> {
        for r in self
            .monitors
            .iter()
            .filter(|r| r.iteration >= since)
            .cloned()
            .collect::<Vec<_>>()
        {
            self.out.send(&self.keys.monitor(self.id), &r).await?;
        }
        if self.finished {
            let status = self.status();
            self.out.send(&self.keys.status(self.id), &status).await?;
        } else if self.asked_to_leave {
            // Not decided yet: the request may have been lost with an env-server that
            // restarted (a restarted one asks for everything held); it ignores a copy.
            let status = Status {
                leaving: true,
                ..self.status()
            };
            self.out.send(&self.keys.status(self.id), &status).await?;
        }
        Ok(())
    }

    pub(crate) fn reject(&mut self, reason: &str) -> Option<AgentInput> {
        self.note_drop(DropKind::Invalid, reason);
        None
    }

    pub(crate) fn note_drop(&mut self, kind: DropKind, reason: &str) {
        if kind == DropKind::Invalid {
            self.rejected += 1;
            tracing::warn!("{}: rejected input: {reason}", self.me);
        } else {
            self.duplicates += 1;
            tracing::debug!("{}: ignored ({kind:?}): {reason}", self.me);
        }
    }
}
