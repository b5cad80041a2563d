//! An episode's end and the membership decisions taken at a boundary: the progress line, the
//! agents released after leaving on request, the requested leaves and joins (from the next
//! iteration on), the evictions of `--evict-after` (the iteration in flight redone from a
//! boundary every member holds), and the start of the next episode.

use super::{expected_of, start_episode, Session};
use crate::*;

impl Session {
    /// Episode t is complete (its checkpoint written): the progress line, the decisions due at
    /// this boundary, then episode t + 1.
    pub(super) async fn episode_done(&mut self, t: u64) -> Result<(), String> {
        let total = self.total;
        self.progress_line(t);
        if let Some(m) = self.monitor.overdue(t) {
            self.server.request_resend(m, None).await?;
        }
        // Agents that left on request at this boundary are needed by nobody now (every member
        // acted in all of episode t, so has completed t - 1).
        let done: Vec<usize> = self
            .server
            .decisions
            .iter()
            .filter(|d| d.at == t && d.requested)
            .flat_map(|d| d.leave.iter().copied())
            .filter(|i| !self.server.released.contains(i))
            .collect();
        if !done.is_empty() {
            self.server.released.extend(done);
            self.server.announce().await?;
        }
        // Members that asked to leave and new agents that asked to join: out of (or in) the
        // run from iteration t + 1 on, decided before its episode starts (nothing is redone;
        // the leavers complete t).
        let epochs = self.epochs;
        let asked: Vec<usize> = std::mem::take(&mut self.server.leaving)
            .into_iter()
            .filter(|&i| t < total && epochs.at(t + 1).is_member(i))
            .collect();
        let joins = match t < total {
            true => decide::admissible(&mut self.server, (t + 1, epochs.at(t + 1)), &asked),
            false => Vec::new(),
        };
        let (mut edges, mut movers) = match t < total {
            true => decide::movable(&mut self.server, (t + 1, epochs.at(t + 1)), &asked),
            false => Default::default(),
        };
        // Edge changes that cannot be made (the graph would fall apart) are refused, and the
        // leaves and joins decided without them.
        if !movers.is_empty() {
            let d = decide::requested(t, asked.clone(), joins.clone(), (edges.clone(), &movers));
            let mut decisions = self.server.decisions.clone();
            decisions.push(d);
            if let Err(e) = EpochSetups::decided(self.base.clone(), &decisions) {
                decide::refuse_moves(
                    &movers,
                    &format!("cannot change edges at iteration {}: {e}", t + 1),
                );
                (edges, movers) = Default::default();
            }
        }
        if t < total && !(asked.is_empty() && joins.is_empty() && movers.is_empty()) {
            let d = decide::requested(t, asked.clone(), joins.clone(), (edges, &movers));
            match decide::decide(&mut self.server, &self.base, &self.out_dir, d) {
                Ok(next) => {
                    self.apply_decision(next, t + 1, &[]).await?;
                    println!(
                        "env-server: decision {}: {}; {} members from iteration {}",
                        self.server.gen(),
                        self.last_cause(),
                        next.at(t + 1).n_members(),
                        t + 1
                    );
                }
                // A join that cannot be made is refused; the run goes on.
                Err(e) if asked.is_empty() && movers.is_empty() => {
                    let why = format!("cannot join at iteration {}: {e}", t + 1);
                    decide::refuse(&mut self.server, &joins, &why);
                    self.server.announce().await?;
                }
                Err(e) => {
                    return self
                        .server
                        .abort(format!("cannot let agents {asked:?} leave: {e}"))
                        .await
                }
            }
        }
        if t < total {
            start_episode(&mut self.env, self.epochs, t + 1, &mut self.out)?;
            self.steps += self.env.horizons().map_or(0, |h| h.steps());
        }
        Ok(())
    }

    /// Every tenth of the run, and at most every 2 s in between (the launcher's progress bar
    /// reads these lines).
    fn progress_line(&mut self, t: u64) {
        let total = self.total;
        if t >= self.next_line
            || t == total
            || self.last_line_at.elapsed() >= Duration::from_secs(2)
        {
            self.last_line_at = Instant::now();
            let w = self.wall();
            println!(
                "env-server: iteration {t}/{total} ({:.0} it/s{}){}",
                t as f64 / w,
                if self.epochs.is_fixed() {
                    String::new()
                } else {
                    format!(", {} members", self.epochs.at(t).n_members())
                },
                self.monitor.last_line()
            );
            if t >= self.next_line {
                self.next_line = t + (total / 10).max(1);
            }
        }
    }

    /// With `--evict-after S`, after the last iteration: a leaver of the schedule (a member
    /// of no iteration left) whose final status has not come and whose process has been gone
    /// for S seconds (it died after its last iteration, its status lost with it) is given
    /// up: the run ends without it, its row of final_theta.json 0 as an evicted agent's, and
    /// summary.json names it (`final_status_missing`). Its theta died with it: no other
    /// process holds it exactly (neighbours hold estimates); the members' rows are exact.
    pub(super) fn give_up_statuses(&mut self) {
        let Some(d) = &self.decider else { return };
        if self.summary.is_some() || self.env.completed() < self.total {
            return;
        }
        let last = self.epochs.at(self.total);
        let gone: Vec<usize> = self
            .statuses_missing()
            .into_iter()
            .filter(|&i| !last.is_member(i) && d.gone_long(&self.server, i))
            .collect();
        if !gone.is_empty() {
            println!(
                "env-server: the final status of agents {gone:?} is given up: they left the run and their processes have been gone for {:.1} s or more (their rows of final_theta.json are 0; summary.json names them)",
                d.after.as_secs_f64()
            );
            self.statuses_given_up.extend(gone);
        }
    }

    /// Members of the epoch in flight whose process has been gone for `--evict-after` are
    /// removed, and the run is redone without them from a boundary: true if it was (the
    /// episode of the boundary has started).
    pub(super) async fn evict_due(&mut self) -> Result<bool, String> {
        let (Some(d), None) = (&self.decider, &self.summary) else {
            return Ok(false);
        };
        let flight = (self.env.completed() + 1).min(self.total);
        let due = d.due(&self.server, self.epochs.at(flight));
        if due.is_empty() {
            return Ok(false);
        }
        let b = decide::boundary(&self.env, &self.server.decisions, &due);
        let decision = Decision {
            gen: 0,
            at: b,
            leave: due.clone(),
            join: Vec::new(),
            edges: None,
            cause: format!(
                "evicted {due:?}: process gone for {:.1} s or more during iteration {flight}",
                d.after.as_secs_f64()
            ),
            requested: false,
        };
        let next = match decide::decide(&mut self.server, &self.base, &self.out_dir, decision) {
            Ok(e) => e,
            Err(e) => {
                return self
                    .server
                    .abort(format!("cannot remove agents {due:?}: {e}"))
                    .await
            }
        };
        // The env core at the boundary before b: the last checkpoint, or the one before it.
        let target = b - 1;
        if self.last_checkpoint.completed != target {
            match self.previous.take().filter(|p| p.completed == target) {
                Some(p) => self.last_checkpoint = p,
                None => {
                    return self
                        .server
                        .abort(format!("cannot redo iteration {b}: the env-server holds no checkpoint of iteration {target}"))
                        .await
                }
            }
        }
        // A joiner evicted before its first iteration leaves the universe: the checkpoint's
        // rows of actions, taken over the larger one, lose its (unasked, non-member) column.
        let u = next.at(target).n();
        for row in &mut self.last_checkpoint.actions {
            row.truncate(u);
        }
        self.env = EnvCore::restore(next.at(target).clone(), &self.last_checkpoint)?;
        for i in &due {
            self.server.evicted.insert(*i);
            self.server.left_at.remove(i);
        }
        self.apply_decision(next, b, &due).await?;
        println!(
            "env-server: decision {}: {}; iteration {b} is redone by the {} members left",
            self.server.gen(),
            self.last_cause(),
            next.at(b).n_members()
        );
        start_episode(&mut self.env, self.epochs, b, &mut self.out)?;
        self.steps += self.env.horizons().map_or(0, |h| h.steps());
        self.progress = Instant::now();
        self.timer.waiting_for(self.env.wanted().as_ref());
        self.next_ask = self.progress + self.timer.timeout();
        Ok(true)
    }

    /// The run goes on under `next` (the epochs after a decision the server has taken) from
    /// iteration b, without the agents `gone`: the telemetry and the final statuses of the
    /// iterations from b on are dropped, the checkpoint is written with the decision, and the
    /// agents are told.
    async fn apply_decision(
        &mut self,
        next: &'static EpochSetups,
        b: u64,
        gone: &[usize],
    ) -> Result<(), String> {
        self.epochs = next;
        self.monitor.rollback(next, b, gone)?;
        self.statuses.retain(|_, s| s.iteration < b);
        self.expected = expected_of(next, self.total, &self.server);
        self.save(self.wall())?;
        self.server.announce().await
    }

    /// The cause of the last decision (for the log line).
    fn last_cause(&self) -> &str {
        self.server
            .decisions
            .last()
            .map_or("", |d| d.cause.as_str())
    }
}
