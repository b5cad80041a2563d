//! Mutated inputs through the decoders, the shells' checks and the cores, in one process:
//! a real run of the scenario (N agent cores and the env core, messages in a queue) is the
//! source of the seed payloads of every key kind, encoded as the processes encode them, and
//! the target: between two real messages, mutants of the latest seeds are delivered to the
//! cores in whatever state the run has reached. Each is routed by its key as the agent, the
//! agent host and the env-server route a sample (`agent/src/lib.rs` `input`,
//! `agent/src/host/route.rs`, `env-server/src/server.rs`), so a decoding error, a refusal
//! by the shell's checks, a drop by a core and an accepted input are told apart and counted.
//! An accepted mutant can steer the run (it is a well-formed message from the right
//! sender): the run is started again when it stalls or ends.

use super::mutate::mutate;
use super::Tally;
use common::model::rng::{stream, Stream, Who};
use common::protocol::agent::{AgentCore, AgentInput, AgentOutput};
use common::protocol::env_core::{EnvCore, EnvInput, EnvOutput};
use common::protocol::membership::{Change, EdgeChange, Epoch, Join, Membership};
use common::protocol::scenario::Setup;
use common::protocol::served::{check_reply, reference_answer, ModelQuery, ModelReply};
use common::protocol::wire::{
    ActBatch, Action, Control, ControlKind, HostedAction, Monitor, NeighbourMsg, ObsBatch,
    Observation, Peer, Resend, Status,
};
use net::codec::{agent_name, decode_gen, encode, host_name};
use net::Keys;
use rand::Rng;
use std::collections::{BTreeMap, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::Instant;

const RUN: &str = "fuzz";
/// Ids beyond the universe that may ask to join (env-server's `MAX_NEW_IDS`).
const MAX_NEW_IDS: usize = 1024;
/// Real messages without an iteration completed before a run is started again.
const NO_PROGRESS: u64 = 20_000;
/// Seeds kept per kind (mutants are drawn from the latest).
const KEEP: usize = 4;

/// What to fuzz.
pub struct Options {
    pub setup: Arc<Setup>,
    /// For a served scenario: the environment whose reference answers the queries.
    pub reference: Option<Arc<Setup>>,
    pub inputs: u64,
    pub seed: u64,
    /// Mutants delivered per real message.
    pub per_message: u32,
    /// Iterations before the run is started again from iteration 1.
    pub iterations: u64,
    /// The agents grouped into this many hosts, for the batch keys (`env/*/host/<h>`).
    pub hosts: usize,
}

enum To {
    Agent(usize, AgentInput),
    Env(EnvInput),
}

/// One run of the cores and the seeds it produced.
struct Driver<'a> {
    o: &'a Options,
    keys: Keys,
    agents: Vec<AgentCore>,
    env: EnvCore,
    queue: VecDeque<To>,
    /// kind -> (key, payload) of the latest real messages of that kind.
    seeds: BTreeMap<&'static str, VecDeque<(String, Vec<u8>)>>,
    host_of: Vec<usize>,
    /// The query the served model was last asked (its answer's mutants are checked on it).
    query: Option<ModelQuery>,
    stalls: u32,
    /// Real messages since a core last completed an iteration, and the completions then.
    since_progress: u64,
    completions: u64,
}

impl<'a> Driver<'a> {
    fn new(o: &'a Options) -> Driver<'a> {
        let s = &o.setup;
        let n = s.n();
        let mut d = Driver {
            o,
            keys: Keys::new("dscp", RUN).expect("a valid run name"),
            agents: (0..n).map(|i| AgentCore::new(Arc::clone(s), i)).collect(),
            env: EnvCore::new(Arc::clone(s)),
            queue: VecDeque::new(),
            seeds: BTreeMap::new(),
            host_of: (0..n).map(|i| i * o.hosts.max(1) / n).collect(),
            query: None,
            stalls: 0,
            since_progress: 0,
            completions: 0,
        };
        for i in 0..n {
            d.queue.push_back(To::Agent(i, AgentInput::Start(1)));
        }
        d.queue.push_back(To::Env(EnvInput::Start(1)));
        d
    }

    fn seed(&mut self, kind: &'static str, key: String, bytes: Vec<u8>) {
        let q = self.seeds.entry(kind).or_default();
        if q.len() == KEEP {
            q.pop_front();
        }
        q.push_back((key, bytes));
    }

    fn host(&self, i: usize) -> String {
        format!("h{}", self.host_of[i])
    }

    fn ids_of(&self, h: &str) -> Option<Vec<usize>> {
        let k: usize = h.strip_prefix('h')?.parse().ok()?;
        let ids: Vec<usize> = (0..self.agents.len())
            .filter(|&i| self.host_of[i] == k)
            .collect();
        (!ids.is_empty()).then_some(ids)
    }

    /// Delivers one real message; false when the queue is empty.
    fn step(&mut self, t: &mut Tally) -> Result<bool, String> {
        let Some(next) = self.queue.pop_front() else {
            return Ok(false);
        };
        t.real += 1;
        match next {
            To::Agent(i, input) => {
                let mut out = Vec::new();
                self.agents[i]
                    .handle(input, &mut out)
                    .map_err(|e| format!("agent {i}: {}", e.0))?;
                self.agent_outputs(i, out);
            }
            To::Env(input) => {
                let mut out = Vec::new();
                self.env.handle(input, &mut out)?;
                self.env_outputs(out)?;
            }
        }
        Ok(true)
    }

    fn agent_outputs(&mut self, i: usize, out: Vec<AgentOutput>) {
        for o in out {
            match o {
                AgentOutput::Act(a) => {
                    self.seed("act", self.keys.act(i), encode(RUN, &agent_name(i), &a));
                    let batch = ActBatch {
                        acts: vec![HostedAction {
                            id: i,
                            gen: 0,
                            act: a.clone(),
                        }],
                    };
                    let h = self.host(i);
                    self.seed(
                        "act-batch",
                        self.keys.act_host(&h),
                        encode(RUN, &host_name(&h), &batch),
                    );
                    self.queue
                        .push_back(To::Env(EnvInput::Action { from: i, action: a }));
                }
                AgentOutput::Send(m) => {
                    let kind = m.body.kind();
                    let key = self.keys.edge(m.from, m.to, kind);
                    self.seed(edge_kind(kind), key, encode(RUN, &agent_name(i), &m));
                    self.queue
                        .push_back(To::Agent(m.to, AgentInput::Neighbour(m)));
                }
                AgentOutput::Done(t) => {
                    let a = &self.agents[i];
                    let status = Status {
                        iteration: t,
                        theta: a.theta().to_vec(),
                        dropped: 0,
                        duplicates: 0,
                        peak_rss_mib: Some(10.0),
                        leaving: false,
                        join: None,
                        moving: None,
                    };
                    let monitor = Monitor {
                        iteration: t,
                        theta_before: vec![0.0; a.theta().len()],
                        theta_after: a.theta().to_vec(),
                        estimates: a.estimates().as_slice().to_vec(),
                    };
                    self.seed(
                        "status",
                        self.keys.status(i),
                        encode(RUN, &agent_name(i), &status),
                    );
                    self.seed(
                        "monitor",
                        self.keys.monitor(i),
                        encode(RUN, &agent_name(i), &monitor),
                    );
                    let since = Resend {
                        since: t,
                        want: None,
                    };
                    self.seed(
                        "resend",
                        self.keys.resend(i),
                        encode(RUN, &agent_name(i), &since),
                    );
                    if t < self.o.iterations {
                        self.queue.push_back(To::Agent(i, AgentInput::Start(t + 1)));
                    }
                }
                AgentOutput::Dropped { .. } => {}
            }
        }
    }

    fn env_outputs(&mut self, out: Vec<EnvOutput>) -> Result<(), String> {
        let mut batches: BTreeMap<String, Vec<(usize, Observation)>> = BTreeMap::new();
        for o in out {
            match o {
                EnvOutput::Observe { to, obs } => {
                    self.seed("obs", self.keys.obs(to), encode(RUN, "env", &obs));
                    batches
                        .entry(self.host(to))
                        .or_default()
                        .push((to, obs.clone()));
                    self.queue
                        .push_back(To::Agent(to, AgentInput::Observation(obs)));
                }
                EnvOutput::Done(t) => {
                    let s = &self.o.setup;
                    let n = s.n();
                    let control = |kind, decisions| Control {
                        kind,
                        scenario_hash: s.hash.clone(),
                        start: 1,
                        iterations: s.spec.iterations,
                        monitor_every: 5,
                        reason: None,
                        decisions_possible: true,
                        decisions,
                        released: Vec::new(),
                        refused: Default::default(),
                    };
                    // A join of a new id with an edge to agent 0, and a leave of the last.
                    let decision = common::protocol::membership::Decision {
                        gen: 1,
                        at: t + 1,
                        leave: vec![n - 1],
                        join: vec![Join {
                            id: n,
                            edges: vec![(0, n)],
                            theta: None,
                        }],
                        edges: None,
                        cause: "fuzz".into(),
                        requested: false,
                    };
                    let go = encode(RUN, "env", &control(ControlKind::Go, Vec::new()));
                    self.seed("ctl/go", self.keys.ctl("go"), go);
                    let members =
                        encode(RUN, "env", &control(ControlKind::Members, vec![decision]));
                    self.seed("ctl/members", self.keys.ctl("members"), members);
                    let join = Status {
                        iteration: 0,
                        theta: Vec::new(),
                        dropped: 0,
                        duplicates: 0,
                        peak_rss_mib: None,
                        leaving: false,
                        join: Some(vec![0, 1]),
                        moving: None,
                    };
                    self.seed(
                        "status/join",
                        self.keys.status(n),
                        encode(RUN, &agent_name(n), &join),
                    );
                    // Agent 0 asks to move: its neighbours but the first, and the last agent.
                    let mut to = s.graph.neighbours(0)[1..].to_vec();
                    to.push(n - 1);
                    let moving = Status {
                        join: None,
                        moving: Some(to),
                        ..join
                    };
                    self.seed(
                        "status/move",
                        self.keys.status(0),
                        encode(RUN, &agent_name(0), &moving),
                    );
                    if t < self.o.iterations {
                        self.queue.push_back(To::Env(EnvInput::Start(t + 1)));
                    }
                }
                EnvOutput::Dropped { .. } => {}
                EnvOutput::Ask(q) => {
                    let Some(reference) = &self.o.reference else {
                        return Err(
                            "a served scenario needs --reference (the tables that answer it)"
                                .into(),
                        );
                    };
                    let reply = reference_answer(reference.env.as_ref(), &q);
                    self.seed(
                        "model-reply",
                        self.keys.model(q.kind()),
                        serde_json::to_vec(&reply).expect("serialises"),
                    );
                    self.query = Some((*q).clone());
                    self.queue.push_back(To::Env(EnvInput::Answer(reply)));
                }
            }
        }
        for (h, obs) in batches {
            let key = self.keys.obs_host(&h);
            self.seed("obs-batch", key, encode(RUN, "env", &ObsBatch { obs }));
        }
        Ok(())
    }

    /// Nothing left to deliver: the targeted requests a stalled process would send (as the
    /// in-process runner does); false when the run is over or stuck.
    fn recover(&mut self) -> bool {
        let done = self.env.completed() >= self.o.iterations
            && self
                .agents
                .iter()
                .all(|a| a.completed() >= self.o.iterations);
        self.stalls += 1;
        if done || self.stalls > 3 {
            return false;
        }
        if let Some(want) = self.env.wanted() {
            for &i in &want.from {
                let ask = AgentInput::Want {
                    to: Peer::Env,
                    want: want.clone(),
                };
                self.queue.push_back(To::Agent(i, ask));
            }
        }
        for i in 0..self.agents.len() {
            let Some(want) = self.agents[i].wanted() else {
                continue;
            };
            let key = self.keys.resend(i);
            let ask = Resend {
                since: want.iteration,
                want: Some(want.clone()),
            };
            self.seed("resend", key, encode(RUN, &agent_name(i), &ask));
            if let common::protocol::wire::Wanted::Observation { .. } = want.what {
                self.queue
                    .push_back(To::Env(EnvInput::Want { to: i, want }));
                continue;
            }
            for &l in &want.from {
                let ask = AgentInput::Want {
                    to: Peer::Agent(i),
                    want: want.clone(),
                };
                if l < self.agents.len() {
                    self.queue.push_back(To::Agent(l, ask));
                }
            }
        }
        true
    }

    /// One mutant of a seed of a kind drawn uniformly, delivered where its key leads.
    fn fuzz_one(&mut self, rng: &mut Stream, t: &mut Tally) {
        if self.seeds.is_empty() {
            return;
        }
        let kinds: Vec<&'static str> = self.seeds.keys().copied().collect();
        let kind = kinds[rng.random_range(0..kinds.len())];
        let q = &self.seeds[kind];
        let (key, bytes) = q[rng.random_range(0..q.len())].clone();
        let key = if rng.random_bool(0.1) {
            mutate_key(rng, &key, self.agents.len())
        } else {
            key
        };
        let bytes = mutate(rng, &bytes);
        t.inputs += 1;
        *t.by_kind.entry(kind).or_default() += 1;
        let start = Instant::now();
        let outcome = catch_unwind(AssertUnwindSafe(|| self.deliver(rng, &key, &bytes)));
        let spent = start.elapsed();
        if spent > t.slowest.0 {
            t.slowest = (spent, format!("{kind} on {key}"));
        }
        match outcome {
            Ok(Ok(o)) => *t.outcomes.entry(format!("{kind}: {o}")).or_default() += 1,
            Ok(Err(e)) => {
                t.core_errors += 1;
                t.failures.push(format!(
                    "{kind} on {key}: a core failed: {e}; payload {}",
                    String::from_utf8_lossy(&bytes)
                ));
            }
            Err(p) => {
                t.panics += 1;
                let what = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
                t.failures.push(format!(
                    "{kind} on {key}: panic {}; payload {}",
                    what.unwrap_or_default(),
                    String::from_utf8_lossy(&bytes)
                ));
                // The cores may be half-updated: a new run.
                *self = Driver::new(self.o);
            }
        }
    }

    /// Routes a payload on `key` as the processes do; the outcome, or a core's error.
    fn deliver(&mut self, rng: &mut Stream, key: &str, bytes: &[u8]) -> Result<String, String> {
        let n = self.agents.len();
        let chunks = self.keys.chunks(key).unwrap_or_default();
        let agent = |s: &str| s.parse::<usize>().ok().filter(|&i| i < n);
        Ok(match chunks.as_slice() {
            ["env", "obs", "host", h] => {
                let Some(ids) = self.ids_of(h) else {
                    return Ok("no receiver (no such host)".into());
                };
                match decode_gen::<ObsBatch>(key, bytes, RUN, "env") {
                    Err(e) => decode_error(&e),
                    Ok((b, _, _)) => match b.obs.iter().find(|(i, _)| !ids.contains(i)) {
                        Some(_) => {
                            "refused by the host: an observation for an agent it does not run"
                                .into()
                        }
                        None => {
                            let mut last = "accepted (empty batch)".to_string();
                            for (i, obs) in b.obs {
                                last = self.feed_agent(i, AgentInput::Observation(obs))?;
                            }
                            last
                        }
                    },
                }
            }
            ["env", "obs", i] => match agent(i) {
                None => "no receiver".into(),
                Some(i) => match decode_gen::<Observation>(key, bytes, RUN, "env") {
                    Err(e) => decode_error(&e),
                    Ok((o, _, _)) => self.feed_agent(i, AgentInput::Observation(o))?,
                },
            },
            ["edge", from, to, kind] => match (from.parse::<usize>().ok(), agent(to)) {
                (_, None) => "no receiver".into(),
                (None, Some(_)) => "refused by the agent: not an edge key".into(),
                (Some(from), Some(to)) => {
                    match decode_gen::<NeighbourMsg>(key, bytes, RUN, &agent_name(from)) {
                        Err(e) => decode_error(&e),
                        Ok((m, _, _)) if m.from != from || m.to != to || m.body.kind() != *kind => {
                            "refused by the agent: sender, receiver or kind differs from the key"
                                .into()
                        }
                        Ok((m, _, _)) => self.feed_agent(to, AgentInput::Neighbour(m))?,
                    }
                }
            },
            ["resend", who] => {
                // An agent's request reaches the env and its neighbours; the env's, the agents.
                let (asker, sender) = match *who {
                    "env" => (Peer::Env, "env".to_string()),
                    l => match l.parse::<usize>() {
                        Ok(l) => (Peer::Agent(l), agent_name(l)),
                        Err(_) => return Ok("refused: not a resend key".into()),
                    },
                };
                match decode_gen::<Resend>(key, bytes, RUN, &sender) {
                    Err(e) => decode_error(&e),
                    // One receiver per input: the env (for an agent's request) or an agent.
                    Ok((ask, _, _)) => match asker {
                        Peer::Agent(l) if l < n && rng.random_bool(0.5) => {
                            let input = match ask.want {
                                Some(want) => EnvInput::Want { to: l, want },
                                None => EnvInput::Resend {
                                    to: l,
                                    since: ask.since,
                                },
                            };
                            format!("at the env, {}", self.feed_env(input)?)
                        }
                        _ => {
                            let input = match ask.want {
                                Some(want) => AgentInput::Want { to: asker, want },
                                None => AgentInput::Resend {
                                    to: asker,
                                    since: ask.since,
                                },
                            };
                            self.feed_agent(rng.random_range(0..n), input)?
                        }
                    },
                }
            }
            ["ctl", _] => match decode_gen::<Control>(key, bytes, RUN, "env") {
                Err(e) => decode_error(&e),
                Ok((c, _, _)) if c.kind == ControlKind::Members => {
                    let s = &self.o.setup;
                    match Membership::decided(&s.graph, &[], &c.decisions) {
                        Err(e) => format!("refused by the agent: {}", class(&e.to_string())),
                        Ok(m) => {
                            match common::protocol::epochs::EpochSetups::new(Arc::clone(s), &m) {
                                Err(e) => {
                                    format!("refused by the agent: {}", class(&e.to_string()))
                                }
                                Ok(_) => "accepted (decisions applied)".into(),
                            }
                        }
                    }
                }
                Ok((c, _, _)) if c.scenario_hash != self.o.setup.hash => {
                    "refused by the agent: another scenario".into()
                }
                Ok(_) => "accepted".into(),
            },
            ["env", "act", "host", h] => {
                let Some(ids) = self.ids_of(h) else {
                    return Ok("refused by the env-server: no such host".into());
                };
                match decode_gen::<ActBatch>(key, bytes, RUN, &host_name(h)) {
                    Err(e) => decode_error(&e),
                    Ok((b, _, _)) if b.acts.iter().any(|a| !ids.contains(&a.id)) => {
                        "refused by the env-server: an action of an agent the host does not run"
                            .into()
                    }
                    Ok((b, _, _)) => {
                        let mut last = "accepted (empty batch)".to_string();
                        for a in b.acts {
                            last = self.feed_env(EnvInput::Action {
                                from: a.id,
                                action: a.act,
                            })?;
                        }
                        last
                    }
                }
            }
            ["env", "act", i] => match agent(i) {
                None => "refused by the env-server: no agent of this run".into(),
                Some(i) => match decode_gen::<Action>(key, bytes, RUN, &agent_name(i)) {
                    Err(e) => decode_error(&e),
                    Ok((a, _, _)) => self.feed_env(EnvInput::Action { from: i, action: a })?,
                },
            },
            ["status", i] => match i.parse::<usize>().ok().filter(|&i| i < n + MAX_NEW_IDS) {
                None => "refused by the env-server: no agent of this run".into(),
                Some(i) => match decode_gen::<Status>(key, bytes, RUN, &agent_name(i)) {
                    Err(e) => decode_error(&e),
                    Ok((s, _, _)) => match (s.join, s.moving) {
                        (None, None) => "accepted".into(),
                        (None, Some(to)) => {
                            // The env-server decides a move as this change of the edges.
                            let g = &self.o.setup.graph;
                            let old = if i < g.n() {
                                g.neighbours(i).to_vec()
                            } else {
                                vec![]
                            };
                            let edges = EdgeChange::moving(i, &old, &to);
                            let change = Change {
                                at: 2,
                                edges: Some(edges),
                                ..Change::default()
                            };
                            match Epoch::initial(g).apply(&change, "a move request") {
                                Err(e) => format!("move refused: {}", class(&e.to_string())),
                                Ok(_) => "move admissible".into(),
                            }
                        }
                        (Some(to), _) => {
                            // The env-server decides a join as this change of the epoch.
                            let change = Change {
                                at: 2,
                                join: vec![Join {
                                    id: i,
                                    edges: to.iter().map(|&l| (l, i)).collect(),
                                    theta: None,
                                }],
                                ..Change::default()
                            };
                            match Epoch::initial(&self.o.setup.graph)
                                .apply(&change, "a join request")
                            {
                                Err(e) => format!("join refused: {}", class(&e.to_string())),
                                Ok(_) => "join admissible".into(),
                            }
                        }
                    },
                },
            },
            ["monitor", i] => match agent(i) {
                None => "refused by the env-server: no agent of this run".into(),
                Some(i) => match decode_gen::<Monitor>(key, bytes, RUN, &agent_name(i)) {
                    Err(e) => decode_error(&e),
                    Ok(_) => "accepted".into(),
                },
            },
            ["model", _] => match serde_json::from_slice::<ModelReply>(bytes) {
                Err(_) => "refused by the env-server: not a reply".into(),
                Ok(r) => match (&self.query, self.o.setup.env.served()) {
                    (Some(q), Some(served)) => match check_reply(served, q, &r) {
                        Err(e) => format!("refused by the env-server: {}", class(&e)),
                        Ok(()) => "accepted".into(),
                    },
                    _ => "no receiver".into(),
                },
            },
            _ => "no receiver (a key nobody subscribes to)".into(),
        })
    }

    fn feed_agent(&mut self, i: usize, input: AgentInput) -> Result<String, String> {
        let mut out = Vec::new();
        self.agents[i].handle(input, &mut out).map_err(|e| e.0)?;
        let outcome = dropped(out.iter().find_map(|o| match o {
            AgentOutput::Dropped { kind, reason } => Some((format!("{kind:?}"), reason.clone())),
            _ => None,
        }));
        self.agent_outputs(i, out);
        Ok(outcome)
    }

    fn feed_env(&mut self, input: EnvInput) -> Result<String, String> {
        let mut out = Vec::new();
        self.env.handle(input, &mut out)?;
        let outcome = dropped(out.iter().find_map(|o| match o {
            EnvOutput::Dropped { kind, reason } => Some((format!("{kind:?}"), reason.clone())),
            _ => None,
        }));
        self.env_outputs(out)?;
        Ok(outcome)
    }
}

fn edge_kind(kind: &str) -> &'static str {
    match kind {
        "mix" => "edge/mix",
        "relay" => "edge/relay",
        "delta" => "edge/delta",
        _ => "edge/other",
    }
}

fn dropped(d: Option<(String, String)>) -> String {
    match d {
        None => "accepted by the core".into(),
        Some((kind, reason)) => format!("dropped by the core ({kind}): {}", class(&reason)),
    }
}

fn decode_error(e: &str) -> String {
    format!("decoding refused: {}", class(e))
}

/// The reason without its particulars (key, numbers, quoted values): a class to count.
pub fn class(reason: &str) -> String {
    let r = reason
        .strip_prefix("key ")
        .map_or(reason, |r| r.split_once(": ").map_or(r, |(_, rest)| rest));
    // serde's messages: the kind of error, without where and what was expected.
    let r = r.split(" at line").next().unwrap_or(r);
    let r = r.split(", expected").next().unwrap_or(r);
    let cut = r
        .find(|c: char| c.is_ascii_digit() || c == '`' || c == '"' || c == '(' || c == '[')
        .unwrap_or(r.len());
    let r = r[..cut].trim_end_matches([' ', ':', ',', '.', '-']);
    r.chars().take(70).collect()
}

/// A key with one chunk changed: a number (an id) to another, or the last chunk to a word.
fn mutate_key(rng: &mut Stream, key: &str, n: usize) -> String {
    let mut chunks: Vec<String> = key.split('/').map(str::to_string).collect();
    let numeric: Vec<usize> = (0..chunks.len())
        .filter(|&k| chunks[k].parse::<usize>().is_ok())
        .collect();
    if !numeric.is_empty() && rng.random_bool(0.7) {
        let k = numeric[rng.random_range(0..numeric.len())];
        chunks[k] = rng.random_range(0..n + 3).to_string();
    } else {
        let last = chunks.len() - 1;
        chunks[last] = [
            "mix",
            "relay",
            "delta",
            "x",
            "env",
            "h0",
            "99999999999999999999",
        ][rng.random_range(0..7)]
        .into();
    }
    chunks.join("/")
}

/// Delivers `o.inputs` mutants; `progress` is called about every second (a `dyn`: the driver
/// is compiled once, in this library, not again in each caller).
pub fn run(o: &Options, progress: &mut dyn FnMut(&Tally)) -> Tally {
    let mut t = Tally::default();
    let mut rng = stream(o.seed, Who::Graph, 7);
    let start = Instant::now();
    let mut last = Instant::now();
    let mut d = Driver::new(o);
    while t.inputs < o.inputs {
        let more = match d.step(&mut t) {
            Ok(more) => more,
            Err(e) => {
                // A real message refused after mutants steered the run: a new run.
                *t.outcomes
                    .entry(format!("(run started again: {})", class(&e)))
                    .or_default() += 1;
                false
            }
        };
        let completions = d.env.completed() + d.agents.iter().map(|a| a.completed()).sum::<u64>();
        if completions > d.completions {
            (d.completions, d.since_progress) = (completions, 0);
        }
        d.since_progress += 1;
        if d.since_progress > NO_PROGRESS {
            // Accepted mutants (resend requests answered, again and again) keep the queue
            // full while the run waits for what one of them took the place of.
            *t.outcomes
                .entry("(run started again: no progress)".into())
                .or_default() += 1;
            t.runs += 1;
            d = Driver::new(o);
            continue;
        }
        if more {
            d.stalls = 0;
        } else if !d.recover() {
            t.runs += 1;
            d = Driver::new(o);
            continue;
        }
        for _ in 0..o.per_message {
            d.fuzz_one(&mut rng, &mut t);
        }
        if last.elapsed().as_secs_f64() >= 1.0 {
            t.elapsed = start.elapsed();
            progress(&t);
            last = Instant::now();
        }
    }
    t.elapsed = start.elapsed();
    t
}
