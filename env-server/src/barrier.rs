//! The join barrier: every agent's liveliness token (with the scenario hash, once per id) before `go`, and the liveliness events after it.

use crate::*;

impl Server {
    /// Waits until every agent (and the expected watchers) holds a liveliness token.
    /// `evict_after`: a restart with `--evict-after`; an agent still missing that long after
    /// the barrier began (5 s at least: the agents' sessions reconnect with a back-off of
    /// up to 4 s, and a host's agents show up after the host), while others are back, is
    /// left to the eviction: it counts as gone from then, so it is evicted `--evict-after`
    /// later unless it comes back, since the others may be waiting for its messages and
    /// would give up.
    pub(crate) async fn join_barrier(
        &mut self,
        inbox: &mut Inbox,
        join: Duration,
        expect_watchers: usize,
        evict_after: Option<Duration>,
    ) -> Result<(), String> {
        let mut watchers = 0usize;
        let began = Instant::now();
        let deadline = began + join;
        let mut evict_at = evict_after.map(|e| began + e.max(Duration::from_secs(5)));
        let awaited = self.awaited();
        while awaited.iter().any(|i| !self.members.contains_key(i)) || watchers < expect_watchers {
            let until = evict_at.map_or(deadline, |e| e.min(deadline));
            let Some(m) = inbox.next_before(until).await else {
                let missing: Vec<usize> = awaited
                    .iter()
                    .copied()
                    .filter(|i| !self.members.contains_key(i))
                    .collect();
                let now = Instant::now();
                if now < deadline {
                    // --evict-after has passed: with some agents back (and the watchers),
                    // the missing are left to the eviction; otherwise look again shortly.
                    if missing.len() < awaited.len() && watchers >= expect_watchers {
                        tracing::warn!("env-server: agents {missing:?} are not back {:?} after the restart; going on without them (evicted unless they come back)", now - began);
                        for i in missing {
                            self.left_at.insert(i, now);
                        }
                        break;
                    }
                    evict_at = Some(now + Duration::from_millis(100));
                    continue;
                }
                let e = format!("agents {missing:?} did not join within {join:?} ({watchers}/{expect_watchers} watchers)");
                return self.abort(e).await;
            };
            if m.source != ALIVE {
                continue; // nothing else is expected before the start
            }
            if m.kind == SampleKind::Put && m.key.contains("/alive/watch/") {
                watchers += 1;
                continue;
            }
            self.membership(&m, 0, false).await?;
        }
        // A host declares its token before its agents' own, but the tokens already there when
        // this process began to watch came in any order (Zenoh's history), so the last agent
        // may have counted before its host was known, and the first observations would go
        // per agent. Every host token precedes its agents' on one link: all are known now.
        let hosts = self.keys.alive_hosts_all();
        let wait = join.min(Duration::from_secs(5));
        for key in net::session::live_tokens(&self.out.session, &hosts, wait).await? {
            let m = Incoming {
                key,
                payload: Vec::new(),
                kind: SampleKind::Put,
                source: ALIVE,
            };
            self.membership(&m, 0, false).await?;
        }
        Ok(())
    }

    /// The ids the join barrier waits for: every id of 0..N but those a decision removed
    /// last (a restart after an eviction or a leave: they do not come back, unless a later
    /// decision let them join again). (A process for an id beyond N would be an agent asking
    /// to join: it joins later.)
    pub(crate) fn awaited(&self) -> Vec<usize> {
        (0..self.setup.n())
            .filter(|&i| self.removed_by(i).is_none())
            .collect()
    }

    /// The decision that removed agent `id`, if the last decision naming it removed it (a
    /// former leaver may have joined again).
    pub(crate) fn removed_by(&self, id: usize) -> Option<&Decision> {
        self.decisions
            .iter()
            .rev()
            .find(|d| d.leave.contains(&id) || d.join.iter().any(|j| j.id == id))
            .filter(|d| d.leave.contains(&id))
    }

    /// Is the liveliness token `key` still declared? Asked three times over about 2 s, so
    /// that a process killed a moment ago (its token not yet withdrawn everywhere) is not
    /// taken for a live one.
    async fn still_alive(&self, key: &str) -> Result<bool, String> {
        for attempt in 0..3 {
            if attempt > 0 {
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
            let found =
                net::session::live_tokens(&self.out.session, key, Duration::from_secs(1)).await?;
            if found.is_empty() {
                return Ok(false);
            }
        }
        Ok(true)
    }

    /// A liveliness change: agents join, leave (a crash: they may come back) and rejoin;
    /// two processes for one agent, a wrong id or scenario, or a second env-server abort.
    pub(crate) async fn membership(
        &mut self,
        m: &Incoming,
        iteration: u64,
        ending: bool,
    ) -> Result<(), String> {
        match (m.kind, self.keys.member(&m.key)) {
            (SampleKind::Delete, Ok(Member::Agent { id, nonce, .. }))
                if self.members.get(&id) == Some(&nonce) =>
            {
                self.members.remove(&id);
                if self.joining.remove(&id).is_some() {
                    tracing::warn!("env-server: agent {id} went away before it was admitted");
                }
                self.left_at.insert(id, Instant::now());
                if iteration > 0 && !ending {
                    if let Some(d) = self.removed_by(id) {
                        // Not a member any more: nothing waits for it.
                        tracing::info!(
                            "env-server: agent {id} exited at iteration {iteration} (removed from iteration {}: {})",
                            d.at,
                            d.cause
                        );
                    } else {
                        tracing::warn!("env-server: agent {id} left at iteration {iteration}; waiting for it to come back");
                    }
                }
            }
            (SampleKind::Put, Ok(Member::Agent { id, hash, nonce })) => {
                let n = self.universe;
                if id >= n + MAX_NEW_IDS {
                    tracing::warn!("env-server: a process claims agent {id}, but the run has {n} ids (0..={}) and a new agent's id must be below {}: ignored", n - 1, n + MAX_NEW_IDS);
                    return Ok(());
                }
                if hash != self.setup.hash {
                    return self.abort(format!("agent {id} runs scenario hash {hash}, the env-server {}: start every process with the same scenario and overrides", self.setup.hash)).await;
                }
                if let Some(d) = self
                    .decisions
                    .iter()
                    .find(|d| d.leave.contains(&id) && !d.requested)
                {
                    tracing::warn!(
                        "env-server: agent {id} came back, but it was removed from iteration {} ({}): refused (it is told so on ctl/members)",
                        d.at,
                        d.cause
                    );
                    return self.announce().await;
                }
                if self.released.contains(&id) && iteration > 0 {
                    // Its process ended after it left (and removed its checkpoint), or was
                    // killed just before it ended: a new one learns that it has nothing to do.
                    tracing::info!("env-server: agent {id} came back after it left on request and was released: told so on ctl/members");
                    self.announce().await?;
                }
                if let Some(other) = self.members.get(&id).filter(|o| **o != nonce) {
                    let other = other.clone();
                    let key = self.keys.alive_agent(id, &hash, &other);
                    if self.still_alive(&key).await? {
                        return self
                            .abort(format!(
                                "two processes claim agent {id} (nonces {other} and {nonce})"
                            ))
                            .await;
                    }
                    // A killed process's token can be seen after its successor's (the
                    // query after a restart answers with what was alive when it was
                    // asked): it is gone, the new process is agent {id}.
                    tracing::info!(
                        "env-server: agent {id}'s process {other} is gone; {nonce} takes over"
                    );
                    self.members.remove(&id);
                    self.left_at.insert(id, Instant::now());
                }
                if !self.members.contains_key(&id) {
                    // (A new agent's first token is no rejoin.)
                    if iteration > 0 && self.left_at.contains_key(&id) {
                        self.rejoins += 1;
                        tracing::info!(
                            "env-server: agent {id} joined again at iteration {iteration}"
                        );
                    }
                    self.members.insert(id, nonce);
                    self.left_at.remove(&id);
                }
            }
            (
                SampleKind::Put,
                Ok(Member::Host {
                    name,
                    hash,
                    nonce,
                    ids,
                }),
            ) => {
                if hash != self.setup.hash {
                    return self.abort(format!("agent host `{name}` runs scenario hash {hash}, the env-server {}: start every process with the same scenario and overrides", self.setup.hash)).await;
                }
                if let Some(&i) = ids.iter().find(|&&i| i >= self.universe) {
                    return self.abort(format!("agent host `{name}` claims agent {i}, but the run has {} ids (0..={}); new agents join as processes of their own", self.universe, self.universe - 1)).await;
                }
                match self.hosts.get(&name) {
                    // Known already (the query after the barrier).
                    Some((o, _)) if *o == nonce => return Ok(()),
                    Some((other, old_ids)) => {
                        let ids_then: Vec<usize> = old_ids.iter().copied().collect();
                        let other = other.clone();
                        let key = self.keys.alive_host(&name, &hash, &other, &ids_then);
                        if self.still_alive(&key).await? {
                            let e = format!(
                                "two processes claim agent host `{name}` (nonces {other} and {nonce})"
                            );
                            return self.abort(e).await;
                        }
                        // As for an agent: the killed host's token came late.
                        tracing::info!("env-server: agent host `{name}`'s process {other} is gone; {nonce} takes over");
                        self.hosts.remove(&name);
                        for i in ids_then {
                            self.host_of.remove(&i);
                            if self.members.get(&i) == Some(&other) {
                                self.members.remove(&i);
                                self.left_at.insert(i, Instant::now());
                            }
                        }
                    }
                    None => {}
                }
                if let Some(i) = ids
                    .iter()
                    .copied()
                    .find(|i| self.members.get(i).is_some_and(|o| *o != nonce))
                {
                    return self
                        .abort(format!(
                            "agent host `{name}` claims agent {i}, which another process runs"
                        ))
                        .await;
                }
                if let Some((i, h)) = ids.iter().find_map(|i| {
                    self.host_of
                        .get(i)
                        .filter(|h| **h != name)
                        .map(|h| (*i, h.clone()))
                }) {
                    return self
                        .abort(format!(
                            "agent hosts `{h}` and `{name}` both claim agent {i}"
                        ))
                        .await;
                }
                for &i in &ids {
                    self.host_of.insert(i, name.clone());
                }
                tracing::info!("env-server: agent host `{name}` runs {} agents ({}); their observations go in one batch per step", ids.len(), common::model::placement::format_ids(&ids));
                self.hosts.insert(name, (nonce, ids.into_iter().collect()));
            }
            (SampleKind::Delete, Ok(Member::Host { name, nonce, .. }))
                if self.hosts.get(&name).is_some_and(|(n, _)| *n == nonce) =>
            {
                // Gone (a crash): its agents' tokens go too; a restarted host declares again.
                if let Some((_, ids)) = self.hosts.remove(&name) {
                    for i in ids {
                        self.host_of.remove(&i);
                    }
                }
            }
            (SampleKind::Put, Ok(Member::Env { nonce, .. })) if nonce != self.nonce => {
                return self
                    .abort(format!(
                        "another env-server (nonce {nonce}) is in run `{}`",
                        self.run
                    ))
                    .await;
            }
            _ => {}
        }
        Ok(())
    }
}
