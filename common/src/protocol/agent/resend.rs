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
    /// Set when the core has switched epochs since (`AgentCore::switch_epoch`): what the
    /// push-sum messages and the neighbours of this iteration were under its own epoch.
    pub(super) crossed: Option<Box<Crossed>>,
}

/// An iteration held across a boundary, as it was under its own epoch: a neighbour still in
/// it (restarted, or a message lost) must get the messages it was sent then, while the core's
/// neighbours and push-sum layout are those of the next epoch, whose balls may differ.
pub(super) struct Crossed {
    /// N_i in that epoch, sorted.
    neighbours: Vec<usize>,
    /// The push-sum message to the k-th of them.
    mix: Vec<NeighbourBody>,
    /// The `SentMix` in its durable form under that epoch's rows (for the checkpoint).
    pub(super) durable: (Params, Weights),
}

impl Crossed {
    /// `sent` as the epoch of `push_sum` and `neighbours` (the one it was sent under) made it.
    pub(super) fn of(sent: &Sent, push_sum: &ParamEstimates, neighbours: &[usize]) -> Crossed {
        let m = sent.mix.as_ref().expect("an iteration's mix is kept");
        let mut durable = (Params::zeros(0, 0), Weights::One(0.0));
        push_sum.durable_sent_into(m, &mut durable);
        Crossed {
            neighbours: neighbours.to_vec(),
            mix: (0..neighbours.len())
                .map(|k| push_sum.message(m, k))
                .collect(),
            durable,
        }
    }
}

impl Sent {
    pub(super) fn clear(&mut self, t: u64) {
        self.t = t;
        self.mix = None;
        self.relays.clear();
        self.actions.clear();
        self.delta = None;
        self.crossed = None;
    }

    /// Position of `l` among the neighbours this iteration was sent to (`now`: the current
    /// epoch's, unless it crossed a boundary since).
    fn position(&self, now: &[usize], l: usize) -> Option<usize> {
        let of = self.crossed.as_ref().map_or(now, |c| &c.neighbours[..]);
        of.binary_search(&l).ok()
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
            send(match &self.crossed {
                Some(c) => c.mix[k].clone(),
                None => push_sum.message(m, k),
            });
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
        if !self.held().any(|s| s.t >= since) {
            // Nothing to send: the asker is ahead (a joiner in its first iteration asks
            // neighbours still in the iteration before, where it is no neighbour yet).
            return;
        }
        let held = self.held().filter(|s| s.t >= since);
        match to {
            Peer::Agent(l) => {
                if !self.was_neighbour(l, since, out) {
                    return;
                }
                for sent in held {
                    if let Some(k) = sent.position(&self.neighbours, l) {
                        sent.resend_to_neighbour(&self.push_sum, (self.id, l, k), None, out);
                    }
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
                match sent.position(&self.neighbours, l) {
                    Some(k) => {
                        sent.resend_to_neighbour(&self.push_sum, (self.id, l, k), Some(what), out)
                    }
                    None => drop_not_neighbour(self.id, l, out),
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

    /// Whether `l` is a neighbour now or was one in an iteration still held (the one before
    /// a boundary): whether a request from `l` can concern this agent.
    pub fn is_or_was_neighbour(&self, l: usize) -> bool {
        self.neighbours.binary_search(&l).is_ok()
            || self
                .held()
                .any(|s| s.position(&self.neighbours, l).is_some())
    }

    /// True if `l` is a neighbour now or was one in an iteration still held (the one before
    /// a boundary); a request from anyone else is dropped: as stale if it starts at an
    /// iteration this agent no longer holds (a delayed request of a former neighbour whose
    /// edge a boundary removed: this agent has gone on without it since), else as invalid.
    fn was_neighbour(&self, l: usize, since: u64, out: &mut Vec<AgentOutput>) -> bool {
        let known = self.is_or_was_neighbour(l);
        let oldest = self.held().map(|s| s.t).min();
        if !known {
            match oldest {
                Some(t) if since < t => drop_input(
                    out,
                    DropKind::Stale,
                    format!(
                        "resend request from agent {l} since iteration {since}, which agent {} no longer holds (held from {t}), and no neighbour since",
                        self.id
                    ),
                ),
                _ => drop_not_neighbour(self.id, l, out),
            }
        }
        known
    }
}

fn drop_not_neighbour(id: usize, l: usize, out: &mut Vec<AgentOutput>) {
    drop_input(
        out,
        DropKind::Invalid,
        format!("resend request from agent {l}, which is not a neighbour of {id}"),
    );
}
