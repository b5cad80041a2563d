//! What the env-server holds of the session (keys, publishers, the agents present, counters) and how it talks: control messages, resend requests, decoding what agents send.

use crate::*;

pub(crate) struct Server {
    pub(crate) out: Outbox,
    pub(crate) keys: Keys,
    pub(crate) run: String,
    pub(crate) setup: Arc<Setup>,
    /// Agent id -> process nonce of the agents present.
    pub(crate) members: BTreeMap<usize, String>,
    /// Agent hosts present (`agent --ids`), name -> (process nonce, the ids it runs).
    pub(crate) hosts: BTreeMap<String, (String, BTreeSet<usize>)>,
    /// Agent id -> the host that runs it (its observations go in that host's batch).
    pub(crate) host_of: std::collections::HashMap<usize, String>,
    pub(crate) nonce: String,
    pub(crate) rejected: u64,
    pub(crate) duplicates: u64,
    /// Agents that left and joined again during the run.
    pub(crate) rejoins: u64,
    /// Resend requests sent: [targeted, for everything held].
    pub(crate) asks: [u64; 2],
    /// The last message decoded was a copy sent again on request.
    pub(crate) copy: bool,
    /// The generation of the last message decoded (`Envelope::gen`).
    pub(crate) sent_gen: u32,
    /// The membership decisions of this run so far (`--evict-after`); their number is this
    /// process's generation.
    pub(crate) decisions: Vec<Decision>,
    /// When each agent's liveliness token went away (cleared when it comes back).
    pub(crate) left_at: BTreeMap<usize, Instant>,
    /// Agents removed by a decision: a comeback is refused.
    pub(crate) evicted: BTreeSet<usize>,
    /// Members that asked to leave (SIGTERM, `--leave-at`), not yet decided.
    pub(crate) leaving: BTreeSet<usize>,
    /// Agents that left on request and may exit (`Control::released`).
    pub(crate) released: Vec<usize>,
    /// New agents that asked to join (`agent --join`), id -> (neighbours, initial theta or
    /// empty), not yet decided.
    pub(crate) joining: BTreeMap<usize, (Vec<usize>, Vec<f64>)>,
    /// Members that asked to change their edges (`agent --move-at`), id -> their neighbours
    /// from the next boundary on, not yet decided.
    pub(crate) moving: BTreeMap<usize, Vec<usize>>,
    /// Requests to join refused, id -> why (`Control::refused`).
    pub(crate) refused: BTreeMap<usize, String>,
    /// The ids of the run so far, 0..U (grows when a new id joins).
    pub(crate) universe: usize,
}

/// How far beyond the ids of the run a new id may be (the graph of every epoch holds a
/// vertex per id of the universe).
pub(crate) const MAX_NEW_IDS: usize = 1024;

impl Server {
    /// `stop`: the end of the run (the `go` signal with its kind changed).
    pub(crate) async fn stop(&mut self, go: &Control) -> Result<(), String> {
        self.control(&Control {
            kind: ControlKind::Stop,
            ..go.clone()
        })
        .await
    }

    /// The number of decisions this process knows (stamped on every message it sends).
    pub(crate) fn gen(&self) -> u32 {
        self.decisions.len() as u32
    }

    /// Tells every agent all decisions so far (on `ctl/members`): sent at each decision, and
    /// again when an agent may have missed it (a resend request, a comeback).
    pub(crate) async fn announce(&mut self) -> Result<(), String> {
        if self.decisions.is_empty() && self.refused.is_empty() {
            return Ok(());
        }
        let c = Control {
            kind: ControlKind::Members,
            scenario_hash: self.setup.hash.clone(),
            start: 0,
            iterations: self.setup.spec.iterations,
            monitor_every: 0,
            reason: None,
            decisions_possible: true,
            decisions: self.decisions.clone(),
            released: self.released.clone(),
            refused: self.refused.clone(),
        };
        self.control(&c).await
    }

    /// Whether a message of agent `from` for iteration t, just decoded, is current
    /// (`membership::is_current`); a stale one is counted and dropped.
    pub(crate) fn current(&mut self, from: usize, what: &str, t: u64) -> bool {
        if is_current(&self.decisions, self.gen(), self.sent_gen, t) {
            return true;
        }
        let reason = format!(
            "{what} of agent {from} for iteration {t} from generation {} (this is {}): computed before a decision that redoes it",
            self.sent_gen,
            self.gen()
        );
        self.note_drop(DropKind::Stale, &reason);
        false
    }

    pub(crate) async fn control(&mut self, c: &Control) -> Result<(), String> {
        let key = self.keys.ctl(match c.kind {
            ControlKind::Go => "go",
            ControlKind::Stop => "stop",
            ControlKind::Abort => "abort",
            ControlKind::Members => "members",
        });
        self.out.send(&key, c).await
    }

    /// Asks the agents for `want` (the actions missing), or for everything since `since`.
    pub(crate) async fn request_resend(
        &mut self,
        since: u64,
        want: Option<Want>,
    ) -> Result<(), String> {
        self.asks[want.is_none() as usize] += 1;
        let key = self.keys.resend_env();
        self.out.send(&key, &Resend { since, want }).await
    }

    /// Tells every agent why the run ends, then fails with the same reason (whatever the
    /// caller would have returned).
    pub(crate) async fn abort<T>(&mut self, reason: String) -> Result<T, String> {
        let c = Control {
            kind: ControlKind::Abort,
            scenario_hash: self.setup.hash.clone(),
            start: 0,
            iterations: self.setup.spec.iterations,
            monitor_every: 0,
            reason: Some(reason.clone()),
            decisions_possible: false,
            decisions: Vec::new(),
            released: Vec::new(),
            refused: Default::default(),
        };
        let _ = self.control(&c).await;
        let _ = self.out.session.close().await;
        Err(reason)
    }

    pub(crate) fn note_drop(&mut self, kind: DropKind, reason: &str) {
        if kind == DropKind::Invalid {
            self.rejected += 1;
            tracing::warn!("env-server: rejected input: {reason}");
        } else {
            self.duplicates += 1;
            tracing::debug!("env-server: ignored ({kind:?}): {reason}");
        }
    }

    /// Sends the observations gathered per host, one `ObsBatch` each (`env/obs/host/<h>`).
    pub(crate) async fn send_batches(
        &mut self,
        batches: &mut BTreeMap<String, Vec<(usize, Observation)>>,
        resent: bool,
    ) -> Result<(), String> {
        for (h, obs) in std::mem::take(batches) {
            let key = self.keys.obs_host(&h);
            self.out.send_copy(&key, &ObsBatch { obs }, resent).await?;
        }
        Ok(())
    }

    /// The agent host h of a key `<a>/<b>/host/<h>` (`<a>/host/<h>` when b is empty), whose
    /// token declared the ids `self.hosts[h].1`; None (refused, counted and logged) for a
    /// host not in the run.
    fn host_of_key(&mut self, m: &Incoming, [a, b]: [&str; 2]) -> Option<String> {
        let h = match self.keys.chunks(&m.key).as_deref() {
            Some([x, y, "host", h]) if *x == a && *y == b => Some(h.to_string()),
            Some([x, "host", h]) if *x == a && b.is_empty() => Some(h.to_string()),
            _ => None,
        };
        if h.as_ref().is_none_or(|h| !self.hosts.contains_key(h)) {
            let why = format!(
                "key {}: no agent host `{}` in this run (no liveliness token of it)",
                m.key,
                h.unwrap_or_default()
            );
            self.note_drop(DropKind::Invalid, &why);
            return None;
        }
        h
    }

    /// Decodes an `ActBatch` on `env/act/host/<h>`: from a host present, sent by it, and
    /// naming only ids that host declared; otherwise the whole batch is rejected (counted and
    /// logged with the reason) and nothing of it is used.
    pub(crate) fn decode_batch(&mut self, m: &Incoming) -> Vec<(usize, Action)> {
        let Some(h) = self.host_of_key(m, ["env", "act"]) else {
            return Vec::new();
        };
        let batch = match decode_gen::<ActBatch>(&m.key, &m.payload, &self.run, &host_name(&h)) {
            Ok((b, copy, _)) => {
                self.copy = copy;
                b
            }
            Err(e) => {
                self.note_drop(DropKind::Invalid, &e);
                return Vec::new();
            }
        };
        let ids = &self.hosts[&h].1;
        if let Some(a) = batch.acts.iter().find(|a| !ids.contains(&a.id)) {
            let why = format!(
                "key {}: host `{h}` sent an action of agent {}, which it does not run (its token declares {}): the batch is refused",
                m.key,
                a.id,
                common::model::placement::format_ids(&ids.iter().copied().collect::<Vec<_>>())
            );
            self.note_drop(DropKind::Invalid, &why);
            return Vec::new();
        }
        // (Each entry's generation is checked as that agent's own message would be.)
        let mut acts = Vec::with_capacity(batch.acts.len());
        for a in batch.acts {
            self.sent_gen = a.gen;
            if self.current(a.id, "action", a.act.iteration) {
                acts.push((a.id, a.act));
            }
        }
        acts
    }

    /// A request on `resend/host/<h>` from agent host h: its name, the members among its
    /// agents (those the env answers), and the request.
    pub(crate) fn decode_host_resend(
        &mut self,
        m: &Incoming,
    ) -> Option<(String, Vec<usize>, Resend)> {
        let h = self.host_of_key(m, ["resend", ""])?;
        let ids: Vec<usize> = self.hosts[&h].1.iter().copied().collect();
        match decode_gen::<Resend>(&m.key, &m.payload, &self.run, &host_name(&h)) {
            Ok((ask, copy, gen)) => {
                self.copy = copy;
                self.sent_gen = gen;
                Some((h, ids, ask))
            }
            Err(e) => {
                self.note_drop(DropKind::Invalid, &e);
                None
            }
        }
    }

    /// Decodes a payload on `<kind>/<i>`, checking that it comes from agent i.
    pub(crate) fn decode_from_agent<T: serde::de::DeserializeOwned>(
        &mut self,
        m: &Incoming,
        kind: &str,
    ) -> Option<(usize, T)> {
        let chunks = self.keys.chunks(&m.key).unwrap_or_default();
        let id = match chunks.as_slice() {
            ["env", "act", i] if kind == "act" => i.parse::<usize>().ok(),
            [k, i] if *k == kind => i.parse::<usize>().ok(),
            _ => None,
        };
        // An id beyond the run's may be a new agent asking to join (on `status/<id>` only).
        let known = |i: &usize| {
            *i < self.universe || (kind == "status" && *i < self.universe + MAX_NEW_IDS)
        };
        let Some(id) = id.filter(known) else {
            self.note_drop(
                DropKind::Invalid,
                &format!("key {}: no agent of this run", m.key),
            );
            return None;
        };
        match decode_gen::<T>(&m.key, &m.payload, &self.run, &agent_name(id)) {
            Ok((v, copy, gen)) => {
                self.copy = copy;
                self.sent_gen = gen;
                Some((id, v))
            }
            Err(e) => {
                self.note_drop(DropKind::Invalid, &e);
                None
            }
        }
    }
}
