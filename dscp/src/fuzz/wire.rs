//! Mutated payloads published into a running deployment over Zenoh, each on a key of the
//! run: the input paths of the real processes (agents, agent hosts, the env-server). The
//! fuzzer watches the run's traffic for seeds (real payloads of every kind it sees, both
//! directions), mutates them, and publishes only mutants that the receiver's decoder must
//! refuse (it decodes each first as the receiver would: type, run and sender), so that the
//! run must end bit-identical to the clean one and every mutant must be rejected, counted
//! once by each process that receives it: the env-server's final "N inputs rejected" must be
//! the `expected` total printed here. Well-formed mutants go to the cores in process
//! (`cores`), where a forged but valid message is allowed to change the run.

use super::mutate::mutate;
use common::model::rng::{stream, Who};
use common::protocol::scenario::Setup;
use common::protocol::wire::{
    ActBatch, Action, Control, ControlKind, Monitor, NeighbourMsg, ObsBatch, Observation, Resend,
    Status,
};
use net::codec::{agent_name, decode_gen, encode, host_name};
use net::session::{Inbox, Publishers};
use net::Keys;
use rand::Rng;
use serde::de::DeserializeOwned;
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

/// How long to wait for a run's first message.
const STARTUP: Duration = Duration::from_secs(120);

pub struct WireOptions {
    pub setup: Setup,
    pub keys: Keys,
    pub run: String,
    pub messages: u64,
    /// Mutants per second (at most).
    pub rate: f64,
    pub seed: u64,
    /// Stop publishing once the run reaches this iteration (so that every mutant arrives
    /// before the agents send their final statuses).
    pub stop_at: u64,
    /// Give up when the run shows no traffic for this long.
    pub quiet: Duration,
    /// The agents run in hosts: resend requests are left out (which hosts hear agent l's
    /// request depends on the placement: those running a neighbour of l but not l).
    pub hosts: bool,
}

#[derive(Default)]
pub struct WireTally {
    pub published: u64,
    /// Mutants a receiver would decode (not sent: they go to `cores`).
    pub decodable: u64,
    /// The rejections the processes must report in all (a key reaching k processes counts k).
    pub expected: u64,
    pub by_kind: BTreeMap<String, u64>,
    pub seen: u64,
    pub last_iteration: u64,
}

/// The kind of a key of the run, and how many processes receive it; None for keys left alone
/// (liveliness, the env's own resend requests, the model's queries).
fn kind_of(keys: &Keys, key: &str, s: &Setup) -> Option<(String, u64)> {
    let n = s.n() as u64;
    let c = keys.chunks(key)?;
    Some(match c.as_slice() {
        ["env", "obs", "host", _] => ("obs-batch".into(), 1),
        ["env", "obs", _] => ("obs".into(), 1),
        ["env", "act", "host", _] => ("act-batch".into(), 1),
        ["env", "act", _] => ("act".into(), 1),
        ["edge", _, _, kind] => (format!("edge/{kind}"), 1),
        // Agent l's request: the env-server and l's neighbours.
        ["resend", l] => {
            let l: usize = l.parse().ok()?;
            ("resend".into(), 1 + s.graph.neighbours(l).len() as u64)
        }
        ["ctl", what] => (format!("ctl/{what}"), n),
        ["status", _] => ("status".into(), 1),
        ["monitor", _] => ("monitor".into(), 1),
        _ => return None,
    })
}

/// Whether the receiver of `key` refuses `bytes` at decoding (as its shell decodes it).
fn refused(keys: &Keys, key: &str, bytes: &[u8], run: &str) -> bool {
    fn no<T: DeserializeOwned>(key: &str, b: &[u8], run: &str, from: &str) -> bool {
        decode_gen::<T>(key, b, run, from).is_err()
    }
    let Some(c) = keys.chunks(key) else {
        return false;
    };
    let id = |s: &str| s.parse::<usize>().ok();
    match c.as_slice() {
        ["env", "obs", "host", _] => no::<ObsBatch>(key, bytes, run, "env"),
        ["env", "obs", _] => no::<Observation>(key, bytes, run, "env"),
        ["env", "act", "host", h] => no::<ActBatch>(key, bytes, run, &host_name(h)),
        ["env", "act", i] => id(i).is_some_and(|i| no::<Action>(key, bytes, run, &agent_name(i))),
        ["edge", l, _, _] => {
            id(l).is_some_and(|l| no::<NeighbourMsg>(key, bytes, run, &agent_name(l)))
        }
        ["resend", l] => id(l).is_some_and(|l| no::<Resend>(key, bytes, run, &agent_name(l))),
        ["ctl", _] => no::<Control>(key, bytes, run, "env"),
        ["status", i] => id(i).is_some_and(|i| no::<Status>(key, bytes, run, &agent_name(i))),
        ["monitor", i] => id(i).is_some_and(|i| no::<Monitor>(key, bytes, run, &agent_name(i))),
        _ => false,
    }
}

/// The iteration a payload belongs to, if it names one (to know how far the run is).
fn iteration_of(bytes: &[u8]) -> Option<u64> {
    let v: serde_json::Value = serde_json::from_slice(bytes).ok()?;
    v.get("msg")?.get("iteration")?.as_u64()
}

pub async fn run(
    session: &zenoh::Session,
    o: &WireOptions,
    progress: &mut dyn FnMut(&WireTally),
) -> Result<WireTally, String> {
    let mut inbox = Inbox::default();
    inbox
        .subscribe(session, &format!("{}/**", o.keys.base()), 0)
        .await?;
    let mut out = Publishers::default();
    let mut seeds: BTreeMap<String, VecDeque<(String, Vec<u8>)>> = BTreeMap::new();
    // What the run sends only at its start and end (the control messages, the statuses):
    // seeds made here, as the env-server and an agent would write them.
    let control = Control {
        kind: ControlKind::Members,
        scenario_hash: o.setup.hash.clone(),
        start: 1,
        iterations: o.setup.spec.iterations,
        monitor_every: 20,
        reason: None,
        decisions_possible: true,
        decisions: Vec::new(),
        released: Vec::new(),
        refused: Default::default(),
    };
    let status = Status {
        iteration: o.setup.spec.iterations,
        theta: vec![0.0; o.setup.dim()],
        dropped: 0,
        duplicates: 0,
        peak_rss_mib: Some(10.0),
        leaving: false,
        join: None,
        moving: None,
    };
    for (kind, key, bytes) in [
        (
            "ctl/members",
            o.keys.ctl("members"),
            encode(&o.run, "env", &control),
        ),
        (
            "status",
            o.keys.status(0),
            encode(&o.run, &agent_name(0), &status),
        ),
    ] {
        seeds
            .entry(kind.into())
            .or_default()
            .push_back((key, bytes));
    }
    let mut t = WireTally::default();
    let mut rng = stream(o.seed, Who::Graph, 8);
    let start = Instant::now();
    let (mut last_report, mut last_seen) = (Instant::now(), Instant::now());
    while t.published < o.messages {
        // Take in what arrived (seeds, and how far the run is).
        while let Ok(m) = inbox.rx.try_recv() {
            t.seen += 1;
            last_seen = Instant::now();
            // The fuzzer hears its own mutants too: only what decodes is the run's.
            if refused(&o.keys, &m.key, &m.payload, &o.run) {
                continue;
            }
            if let Some(it) = iteration_of(&m.payload) {
                t.last_iteration = t.last_iteration.max(it);
            }
            if let Some((kind, _)) = kind_of(&o.keys, &m.key, &o.setup) {
                if o.hosts && kind == "resend" {
                    continue;
                }
                let q = seeds.entry(kind).or_default();
                if q.len() == 4 {
                    q.pop_front();
                }
                q.push_back((m.key, m.payload));
            }
        }
        if t.last_iteration >= o.stop_at {
            break;
        }
        // Before the run's first message: the processes may take a while to start.
        let patience = if t.seen == 0 {
            o.quiet.max(STARTUP)
        } else {
            o.quiet
        };
        if last_seen.elapsed() > patience {
            return Err(format!(
                "no traffic of run `{}` for {patience:?} (is it running? it saw {} messages, up to iteration {})",
                o.run, t.seen, t.last_iteration
            ));
        }
        // Wait for the run to be going (every process subscribed) before the first mutant.
        if t.last_iteration < 2 {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        }
        let kinds: Vec<&String> = seeds.keys().collect();
        let kind = kinds[rng.random_range(0..kinds.len())].clone();
        let q = &seeds[&kind];
        let (key, bytes) = q[rng.random_range(0..q.len())].clone();
        let bytes = mutate(&mut rng, &bytes);
        if !refused(&o.keys, &key, &bytes, &o.run) {
            t.decodable += 1;
            continue;
        }
        let (_, receivers) = kind_of(&o.keys, &key, &o.setup).expect("a seed's key");
        out.put(session, &key, bytes).await?;
        t.published += 1;
        t.expected += receivers;
        *t.by_kind.entry(kind).or_default() += 1;
        // Pace to the rate.
        let due = start + Duration::from_secs_f64(t.published as f64 / o.rate);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            tokio::time::sleep(wait).await;
        }
        if last_report.elapsed() > Duration::from_secs(1) {
            progress(&t);
            last_report = Instant::now();
        }
    }
    Ok(t)
}
