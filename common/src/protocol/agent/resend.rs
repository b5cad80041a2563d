//! What an iteration sent, kept to answer `Resend` and `Want` (loss recovery, restarts).

use super::*;

/// What an agent sent in one iteration, to answer `Resend`.
#[derive(Default)]
#[repr(C)]
pub(super) struct Sent {
    /// a_{i,0}, a_{i,1}, ...: the actions sent, by step (first: a rollout step pushes here).
    pub(super) actions: Vec<usize>,
    pub(super) t: u64,
    /// What the push-sum messages were made of (set at the start); each neighbour's message
    /// is made again from it for a resend.
    pub(super) mix: Option<SentMix>,
    pub(super) relays: Vec<Relay>,
    /// The change, once sent.
    pub(super) delta: Option<Arc<[f64]>>,
}

impl Sent {
    pub(super) fn clear(&mut self, t: u64) {
        self.t = t;
        self.mix = None;
        self.relays.clear();
        self.actions.clear();
        self.delta = None;
    }

    /// What this iteration sent to neighbour `l`, the `k`-th: all of it, or the one kind
    /// `only`.
    pub(super) fn resend_to_neighbour(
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
    pub(super) fn resend_to_env(&self, only: Option<u64>, out: &mut Vec<AgentOutput>) {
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

impl AgentCore {
    /// Answers `Resend { to, since }`: what this agent still holds of iteration `since` and
    /// later for `to` goes out again.
    pub(super) fn resend(&mut self, to: Peer, since: u64, out: &mut Vec<AgentOutput>) {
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
    pub(super) fn answer(&mut self, to: Peer, want: &Want, out: &mut Vec<AgentOutput>) {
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
    pub(super) fn held(&self) -> impl Iterator<Item = &Sent> {
        self.last_sent
            .iter()
            .chain(self.work.as_ref().map(|w| &w.sent))
    }

    /// Position of `l` among the neighbours; a request from a non-neighbour is dropped.
    pub(super) fn neighbour_position(&self, l: usize, out: &mut Vec<AgentOutput>) -> Option<usize> {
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
