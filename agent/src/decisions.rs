//! Membership decisions in an agent process: the env-server's decisions applied (a
//! boundary to go on from or to redo from, the epochs rebuilt), messages of another
//! generation held or dropped (`membership::is_current`), and a graceful leave asked for.

use crate::delivery::{Admit, Delivery};
use crate::Agent;
use common::protocol::agent::{AgentCore, AgentInput, AgentOutput, DropKind};
use common::protocol::epochs::EpochSetups;
use common::protocol::membership::{is_current, Decision};
use common::protocol::scenario::Setup;
use common::protocol::wire::Status;
use net::session::Incoming;
use std::sync::Arc;

/// The epochs of the scenario with the run's `decisions` applied.
pub(crate) fn epochs_after(
    base: &Arc<Setup>,
    decisions: &[Decision],
) -> Result<EpochSetups, String> {
    EpochSetups::decided(base.clone(), decisions)
        .map(|(e, _)| e)
        .map_err(|e| e.to_string())
}

impl Agent {
    /// SIGTERM or `--leave-at`: asks the env-server to remove this agent at its next
    /// boundary (a status marked `leaving`); the agent goes on until the decision comes.
    pub(crate) async fn ask_to_leave(&mut self) -> Result<(), String> {
        self.asked_to_leave = true;
        if self.finished {
            return Ok(()); // already done: nothing to leave
        }
        tracing::info!(
            "{}: asks to leave the run after iteration {}",
            self.me,
            self.core.completed()
        );
        let status = Status {
            leaving: true,
            ..self.status()
        };
        self.out.send(&self.keys.status(self.id), &status).await
    }

    /// `--move-at`: asks the env-server to change this agent's neighbours from its next
    /// boundary on (a status with `moving`), once; the agent goes on, and the decision (or
    /// none, if refused) comes on `ctl/members` like any other.
    pub(crate) async fn ask_to_move(&mut self) -> Result<(), String> {
        let Some((_, to)) = self.move_at.take() else {
            return Ok(());
        };
        if self.finished {
            return Ok(());
        }
        tracing::info!(
            "{}: asks to change its neighbours to {to:?} after iteration {}",
            self.me,
            self.core.completed()
        );
        let status = Status {
            moving: Some(to),
            ..self.status()
        };
        self.out.send(&self.keys.status(self.id), &status).await
    }

    /// Not a member any more, for good.
    pub(crate) fn left(&self) -> bool {
        self.finished && self.core.completed() < self.go.as_ref().map_or(0, |g| g.iterations)
    }

    /// `input` if it is current at this agent's generation (`membership::is_current`); one
    /// from a later generation waits until this agent learns that decision, an earlier one
    /// for an iteration a decision redoes is dropped.
    pub(crate) fn if_current(
        &mut self,
        m: Incoming,
        gen: u32,
        t: u64,
        input: AgentInput,
    ) -> Option<AgentInput> {
        match self.admit(gen, t, &|| format!("key {}", m.key)) {
            Admit::Yes => Some(input),
            Admit::Later => {
                self.hold(Delivery::Wire(m));
                None
            }
            Admit::No => None,
        }
    }

    /// Whether an input of iteration t from generation `gen` is current (Yes), from a later
    /// generation (Later: hold it), or computed before a decision that redoes t (No: dropped
    /// and counted; `label` names it in the log).
    pub(crate) fn admit(&mut self, gen: u32, t: u64, label: &dyn Fn() -> String) -> Admit {
        let own = self.decisions.len() as u32;
        if gen > own {
            return Admit::Later;
        }
        if !is_current(&self.decisions, own, gen, t) {
            self.note_drop(
                DropKind::Stale,
                &format!("{}: iteration {t} from generation {gen} (this is {own}): computed before a decision that redoes it", label()),
            );
            return Admit::No;
        }
        Admit::Yes
    }

    /// Keeps an input of a later generation until this agent learns that decision.
    pub(crate) fn hold(&mut self, d: Delivery) {
        if self.ahead.len() < 4096 {
            self.ahead.push(d);
        }
    }

    /// Applies the membership decisions the env-server announced (all so far, in order):
    /// rebuilds the epochs, goes back to the boundary before the earliest new one (the
    /// checkpoint it holds there: the last, or the one before) and begins again from it under
    /// the new epoch. Removed itself, it stops with the reason (a comeback is refused).
    pub(crate) async fn apply(
        &mut self,
        decisions: Vec<Decision>,
        out: &mut Vec<AgentOutput>,
    ) -> Result<(), String> {
        let known = self.decisions.len();
        if decisions.len() <= known || decisions[..known] != self.decisions[..] {
            return Ok(()); // old news (or not this run's history: the env-server is the authority)
        }
        if let Some(d) = decisions[known..]
            .iter()
            .find(|d| d.leave.contains(&self.id) && !(d.requested && self.asked_to_leave))
        {
            return Err(format!(
                "the env-server removed agent {} from run `{}` at iteration {} ({}); a comeback under this id is refused",
                self.id, self.run, d.at, d.cause
            ));
        }
        let b = decisions[known..]
            .iter()
            .map(|d| d.at)
            .min()
            .expect("new decisions");
        self.epochs = epochs_after(&self.base, &decisions)?;
        self.decisions = decisions;
        self.out.gen = self.decisions.len() as u32;
        self.monitors.retain(|r| r.iteration < b);
        self.replay.extend(self.ahead.drain(..));
        if let (Some(f), true) = (self.pending_join, self.core.is_idle()) {
            // Not started yet: it joins under the new epochs (at the same boundary; decisions
            // only remove others).
            let e = self
                .epochs
                .all()
                .iter()
                .find(|e| e.first >= f && e.is_member(self.id))
                .cloned()
                .ok_or_else(|| {
                    format!("agent {}: no epoch to join after the decisions", self.id)
                })?;
            self.pending_join = Some(e.first);
            self.core = AgentCore::join(e, self.id, None)?;
            return self.save_state();
        }
        // Nothing of iteration b or later begun (behind b, or idle after b - 1): what it has
        // is current; it goes on and switches at b like at any boundary.
        let begun = self.core.completed() + u64::from(!self.core.is_idle());
        if begun < b {
            // What the core holds for iteration b was admitted under the old generation: a
            // neighbour that had begun b before it learnt the decision redoes b (below), so
            // that copy is stale.
            for i in self.core.drop_held_from(b) {
                let what = match &i {
                    AgentInput::Observation(o) => format!("the observation of step {}", o.step),
                    AgentInput::Neighbour(m) => format!("{} from {}", m.body.kind(), m.from),
                    _ => String::new(),
                };
                self.note_drop(
                    DropKind::Stale,
                    &format!("{what}: iteration {b} held from generation {known}, before the decision that redoes it"),
                );
            }
            tracing::info!(
                "{}: membership decision {}: {}; from iteration {b}",
                self.me,
                self.decisions.len(),
                self.decisions.last().map_or("", |d| d.cause.as_str())
            );
            return Ok(());
        }
        // Back to the boundary before b: what this agent was about to send of iteration b or
        // later is not current any more.
        out.clear();
        let want = b - 1;
        if !self.epochs.at(want).is_member(self.id) {
            // A joiner sent back before its first iteration (an eviction that redoes it, or
            // the iteration before): its checkpoint is its join under the epochs before the
            // decision, whose balls may hold the evicted. It joins again under the new ones,
            // with the theta its join brought (`begin` waits if its epoch starts later).
            let e = self
                .epochs
                .all()
                .iter()
                .find(|e| e.first > want && e.is_member(self.id))
                .cloned()
                .ok_or_else(|| {
                    format!("agent {}: no epoch to join after the decisions", self.id)
                })?;
            self.core = AgentCore::join(e, self.id, None)?;
            self.saved.clear();
        } else {
            let Some(c) = self.saved.iter().find(|c| c.completed == want).cloned() else {
                return Err(format!(
                    "agent {}: the env-server redoes iteration {b}, but this agent holds no checkpoint of iteration {want} (only of {:?})",
                    self.id,
                    self.saved.iter().map(|c| c.completed).collect::<Vec<_>>()
                ));
            };
            self.saved.retain(|s| s.completed <= want);
            self.core = AgentCore::restore(self.epochs.at(want).clone(), c)
                .map_err(|e| format!("agent {}: {e}", self.id))?;
        }
        self.rewinds += 1;
        self.theta_before = self.core.theta().to_vec();
        self.finished = false;
        self.pending_join = None;
        tracing::info!(
            "{}: membership decision {}: {}; from iteration {b} (this agent goes on from iteration {})",
            self.me,
            self.decisions.len(),
            self.decisions.last().map_or("", |d| d.cause.as_str()),
            want + 1
        );
        let last = self.go.as_ref().expect("running").iterations;
        self.save_state()?;
        if want < last {
            self.begin(want + 1, out).await
        } else {
            self.finish().await
        }
    }
}
