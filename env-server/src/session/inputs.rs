//! What comes in: the agents' actions (one agent's, or a host's batch), final statuses (and
//! requests to join or leave), telemetry reports, resend requests and liveliness changes;
//! and a silence: what is missing is asked for again, and after `--patience` without
//! progress the run is aborted with what it waited for.

use super::{resend_since, Session};
use crate::*;

impl Session {
    /// Waits for the next message (until a resend, an eviction or the patience is due) and
    /// acts on it; false when the run is over (the agents did not leave after the stop).
    pub(super) async fn next_input(&mut self) -> Result<bool, String> {
        let flight = self.epochs.at((self.env.completed() + 1).min(self.total));
        let evict_at = self
            .decider
            .as_ref()
            .filter(|_| self.summary.is_none())
            .and_then(|d| d.next_due(&self.server, flight));
        let deadline = self.next_ask.min(self.progress + self.patience);
        let deadline = evict_at.map_or(deadline, |e| deadline.min(e));
        let Some(m) = self.inbox.next_before(deadline).await else {
            if evict_at.is_some_and(|e| Instant::now() >= e) {
                return Ok(true);
            }
            return self.silence().await;
        };
        self.input(m).await?;
        Ok(true)
    }

    /// Nothing came before the deadline: after --patience without progress the run is
    /// aborted (or, after the stop, ends); otherwise what is missing is asked for again.
    async fn silence(&mut self) -> Result<bool, String> {
        let (patience, total) = (self.patience, self.total);
        if Instant::now() >= self.progress + patience {
            if self.summary.is_some() {
                tracing::warn!(
                    "env-server: agents {:?} did not leave within {patience:?} after the stop",
                    self.server.members.keys().collect::<Vec<_>>()
                );
                return Ok(false);
            }
            let missing = self.statuses_missing();
            let waiting = if self.env.completed() < total {
                self.env.waiting_for()
            } else if !missing.is_empty() {
                format!("the final status of agents {missing:?} (restart them: each resumes from its checkpoint and sends it; or give --evict-after S to end the run without the statuses of agents gone for S seconds)")
            } else {
                self.monitor.waiting_for()
            };
            let gone: Vec<usize> = (0..self.n)
                .filter(|i| !self.server.members.contains_key(i))
                .collect();
            let gone = if gone.is_empty() {
                String::new()
            } else {
                format!(" (agents {gone:?} left and did not come back)")
            };
            return self
                .server
                .abort(format!(
                    "waited {patience:?} without progress for {waiting}{gone}"
                ))
                .await;
        }
        if self.summary.is_some() {
            self.server.stop(&self.go).await?;
        } else {
            // The actions missing, unless telemetry is missing too or the wait has reached
            // --resend-after: then everything held since.
            let since = resend_since(&self.env, &self.monitor);
            let want = self
                .env
                .wanted()
                .filter(|_| !self.timer.at_bound() && since == self.env.completed() + 1);
            self.server.request_resend(since, want).await?;
            // An agent that missed a decision waits for the wrong messages.
            self.server.announce().await?;
        }
        self.timer.backed_off();
        self.next_ask = Instant::now() + self.timer.timeout();
        Ok(true)
    }

    /// One message; what it makes the env core do is in `out`.
    async fn input(&mut self, m: Incoming) -> Result<(), String> {
        let total = self.total;
        let mut progressed = false;
        match m.source {
            ACT => {
                if let Some((from, action)) = self
                    .server
                    .decode_from_agent::<Action>(&m, "act")
                    .filter(|(from, a)| self.server.current(*from, "action", a.iteration))
                {
                    self.env
                        .handle(EnvInput::Action { from, action }, &mut self.out)?;
                    for o in self.out.iter_mut() {
                        if let EnvOutput::Dropped { reason, .. } = o {
                            *reason = format!("key {}: {reason}", m.key);
                        }
                    }
                    progressed = !self
                        .out
                        .iter()
                        .any(|o| matches!(o, EnvOutput::Dropped { .. }));
                }
            }
            ACT_HOST => {
                for (from, action) in self.server.decode_batch(&m) {
                    let before = self.out.len();
                    self.env
                        .handle(EnvInput::Action { from, action }, &mut self.out)?;
                    for o in self.out[before..].iter_mut() {
                        if let EnvOutput::Dropped { reason, .. } = o {
                            *reason = format!("key {} (agent {from}): {reason}", m.key);
                        }
                    }
                    progressed |= !self.out[before..]
                        .iter()
                        .any(|o| matches!(o, EnvOutput::Dropped { .. }));
                }
            }
            STATUS => {
                let Some((from, s)) = self
                    .server
                    .decode_from_agent::<Status>(&m, "status")
                    .filter(|(from, s)| self.server.current(*from, "status", s.iteration))
                else {
                    return Ok(());
                };
                if let Some(neighbours) = s.join {
                    let flight = (self.env.completed() + 1).min(total);
                    let done = self.summary.is_some() || self.env.completed() >= total;
                    decide::ask_to_join(
                        &mut self.server,
                        self.epochs,
                        flight,
                        from,
                        (neighbours, s.theta),
                        done,
                    );
                    // It needs the start signal, and the decisions if one admitted it.
                    self.server.control(&self.go).await?;
                    return self.server.announce().await;
                }
                if let Some(neighbours) = s.moving {
                    let flight = (self.env.completed() + 1).min(total);
                    if self.epochs.at(flight).is_member(from) {
                        println!(
                            "env-server: agent {from} asks to change its neighbours to {neighbours:?} after iteration {}",
                            s.iteration
                        );
                        self.server.moving.insert(from, neighbours);
                    } else {
                        tracing::warn!("env-server: refused agent {from}'s request to change its neighbours: it is not a member at iteration {flight}");
                    }
                    return Ok(());
                }
                if s.leaving {
                    if self
                        .epochs
                        .at((self.env.completed() + 1).min(total))
                        .is_member(from)
                        && self.server.leaving.insert(from)
                    {
                        println!(
                            "env-server: agent {from} asks to leave after iteration {}",
                            s.iteration
                        );
                    }
                    return Ok(());
                }
                // An agent that leaves for good sends its status after its last iteration.
                let Some(last) = self.epochs.last_iteration(from, total) else {
                    self.server.note_drop(DropKind::Invalid, &format!("key {}: a status of agent {from}, which is a member in none of iterations 1..={total}", m.key));
                    return Ok(());
                };
                let dim = self.setup.dim();
                if s.iteration != last
                    || s.theta.len() != dim
                    || !s.theta.iter().all(|x| x.is_finite())
                {
                    self.server.note_drop(DropKind::Invalid, &format!("key {}: status of agent {from} for iteration {} with {} values (expected iteration {last}, {dim} finite values)", m.key, s.iteration, s.theta.len()));
                } else if let std::collections::btree_map::Entry::Vacant(e) =
                    self.statuses.entry(from)
                {
                    e.insert(s);
                    progressed = true;
                    // Durable at once: a leaver sends it once and exits.
                    self.save(self.wall())?;
                } else {
                    self.server.note_drop(
                        DropKind::Duplicate,
                        &format!("status of agent {from} again"),
                    );
                }
            }
            MONITOR => {
                if let Some((from, r)) = self
                    .server
                    .decode_from_agent::<Monitor>(&m, "monitor")
                    .filter(|(from, r)| self.server.current(*from, "monitor report", r.iteration))
                {
                    let wall = self.wall();
                    match self.monitor.add(from, r, wall) {
                        Ok(true) => progressed = true,
                        Ok(false) => self.server.note_drop(
                            DropKind::Duplicate,
                            &format!("monitor report of agent {from} again"),
                        ),
                        Err(e) => self
                            .server
                            .note_drop(DropKind::Invalid, &format!("key {}: {e}", m.key)),
                    }
                }
            }
            RESEND if m.key.ends_with("/resend/env") => {} // our own request
            RESEND | RESEND_HOST => {
                // An agent asks again for what it missed; an agent host once for all its agents.
                let asked = match m.source {
                    RESEND => self
                        .server
                        .decode_from_agent::<Resend>(&m, "resend")
                        .map(|(from, ask)| (format!("agent {from}"), vec![from], ask)),
                    _ => self
                        .server
                        .decode_host_resend(&m)
                        .map(|(h, ids, ask)| (format!("agent host `{h}`"), ids, ask)),
                };
                if let Some((who, ids, ask)) = asked {
                    if self.summary.is_some() {
                        self.server.stop(&self.go).await?;
                    } else {
                        tracing::debug!("env-server: {who} asks again for {ask}");
                        self.server.announce().await?;
                        for to in ids {
                            let input = match &ask.want {
                                Some(want) => EnvInput::Want {
                                    to,
                                    want: want.clone(),
                                },
                                None => EnvInput::Resend {
                                    to,
                                    since: ask.since,
                                },
                            };
                            self.env.handle(input, &mut self.out)?;
                        }
                        self.answered = true;
                    }
                }
            }
            ALIVE => {
                let next = self.env.completed() + 1;
                let done = self.summary.is_some();
                self.server.membership(&m, next, done).await?
            }
            _ => {}
        }
        if progressed {
            let now = Instant::now();
            let wait = self.env.wanted().map(|w| (w.iteration, w.what));
            // (With agent hosts the actions of a step come in a few batches: sampled per wait.)
            let bursts = !self.server.hosts.is_empty();
            self.waits.progress(
                &mut self.timer,
                bursts,
                now,
                self.progress,
                wait,
                self.server.copy,
            );
            self.timer.waiting_for(self.env.wanted().as_ref());
            self.progress = now;
            self.next_ask = self.progress + self.timer.timeout();
        }
        Ok(())
    }
}
