//! Property-based fuzzing (proptest) of the payload decoder and the scenario parser, seeded
//! from the small corpus in `tests/corpus/`: every corpus file must parse as it is, and every
//! mutation of one (bytes flipped, cut, duplicated, numbers made extreme) must give a value
//! or an error naming the problem, never a panic; decoded messages are then fed to the cores,
//! which must drop or use them, never panic.
//!
//! `cargo test -p dscp-tests --test corpus_fuzz -- --ignored regenerate_wire_corpus` rewrites
//! `tests/corpus/wire/` from a real tiny-line iteration through the real encoder.

use common::protocol::agent::{AgentCore, AgentInput, AgentOutput};
use common::protocol::env_core::{EnvCore, EnvInput, EnvOutput};
use common::protocol::scenario::ScenarioSpec;
use common::protocol::wire::{Action, Control, Monitor, NeighbourMsg, Observation, Resend, Status};
use dscp_tests::setup;
use net::codec::{decode, encode};
use proptest::prelude::*;
use std::path::PathBuf;

fn corpus(kind: &str) -> Vec<(String, Vec<u8>)> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("corpus")
        .join(kind);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().to_string(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect()
}

/// One mutation of a byte string.
#[derive(Clone, Debug)]
enum Mutation {
    Flip(usize, u8),
    Cut(usize),
    Remove(usize),
    Repeat(usize, usize),
    Extreme(usize, usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 32u8..127).prop_map(|(k, b)| Mutation::Flip(k, b)),
        any::<usize>().prop_map(Mutation::Cut),
        any::<usize>().prop_map(Mutation::Remove),
        (any::<usize>(), 1usize..64).prop_map(|(k, l)| Mutation::Repeat(k, l)),
        (any::<usize>(), 0usize..9).prop_map(|(k, e)| Mutation::Extreme(k, e)),
    ]
}

fn apply(bytes: &[u8], ms: &[Mutation]) -> Vec<u8> {
    const EXTREME: [&str; 9] = [
        "-1",
        "0",
        "1e400",
        "-1e400",
        "NaN",
        "18446744073709551616",
        "null",
        "\"x\"",
        "[]",
    ];
    let mut b = bytes.to_vec();
    for m in ms {
        if b.is_empty() {
            break;
        }
        match *m {
            Mutation::Flip(k, x) => {
                let k = k % b.len();
                b[k] = x;
            }
            Mutation::Cut(k) => b.truncate(k % b.len()),
            Mutation::Remove(k) => {
                b.remove(k % b.len());
            }
            Mutation::Repeat(k, l) => {
                let k = k % b.len();
                let piece = b[k..(k + l).min(b.len())].to_vec();
                b.splice(k..k, piece);
            }
            Mutation::Extreme(k, e) => {
                // Replace the number (or token) at k.
                let k = k % b.len();
                let end = (k..b.len())
                    .find(|&i| !(b[i].is_ascii_alphanumeric() || b"-+.".contains(&b[i])))
                    .unwrap_or(b.len());
                b.splice(k..end.max(k), EXTREME[e].bytes());
            }
        }
    }
    b
}

/// Decodes as every message type, and feeds what decodes to the cores.
fn decode_everything(key: &str, bytes: &[u8], agent: &mut AgentCore, env: &mut EnvCore) {
    let run = "corpus";
    let _ = decode::<Control>(key, bytes, run, "env");
    let _ = decode::<Status>(key, bytes, run, "agent/1");
    let _ = decode::<Monitor>(key, bytes, run, "agent/1");
    let _ = decode::<Resend>(key, bytes, run, "agent/1");
    let mut out = Vec::new();
    if let Ok(o) = decode::<Observation>(key, bytes, run, "env") {
        agent.handle(AgentInput::Observation(o), &mut out).unwrap();
    }
    if let Ok(m) = decode::<NeighbourMsg>(key, bytes, run, "agent/0") {
        agent.handle(AgentInput::Neighbour(m), &mut out).unwrap();
    }
    let mut env_out = Vec::new();
    if let Ok(a) = decode::<Action>(key, bytes, run, "agent/1") {
        env.handle(EnvInput::Action { from: 1, action: a }, &mut env_out)
            .unwrap();
    }
    if let Ok(r) = decode::<Resend>(key, bytes, run, "agent/1") {
        env.handle(
            EnvInput::Resend {
                to: 1,
                since: r.since,
            },
            &mut env_out,
        )
        .unwrap();
    }
}

fn fresh_cores() -> (AgentCore, EnvCore) {
    let s = setup("tiny-line");
    let mut agent = AgentCore::new(s.clone(), 1);
    let mut env = EnvCore::new(s);
    agent.handle(AgentInput::Start(1), &mut Vec::new()).unwrap();
    env.handle(EnvInput::Start(1), &mut Vec::new()).unwrap();
    (agent, env)
}

#[test]
fn the_corpus_decodes_as_it_is() {
    let wire = corpus("wire");
    assert!(wire.len() >= 8, "the wire corpus is missing");
    for (name, bytes) in &wire {
        let kind = name.trim_end_matches(".json");
        let ok = match kind {
            "observation" => decode::<Observation>("k", bytes, "corpus", "env").is_ok(),
            "action" => decode::<Action>("k", bytes, "corpus", "agent/1").is_ok(),
            "mix" | "relay" | "delta" => {
                decode::<NeighbourMsg>("k", bytes, "corpus", "agent/0").is_ok()
            }
            "control" => decode::<Control>("k", bytes, "corpus", "env").is_ok(),
            "status" => decode::<Status>("k", bytes, "corpus", "agent/1").is_ok(),
            "monitor" => decode::<Monitor>("k", bytes, "corpus", "agent/1").is_ok(),
            "resend" => decode::<Resend>("k", bytes, "corpus", "agent/1").is_ok(),
            other => panic!("unknown corpus file {other}"),
        };
        assert!(ok, "corpus file {name} does not decode");
    }
    for (name, bytes) in corpus("scenario") {
        let text = String::from_utf8(bytes).unwrap();
        let parsed = ScenarioSpec::from_json(&text)
            .map_err(|e| e.to_string())
            .and_then(|s| s.build().map(|_| ()).map_err(|e| e.to_string()));
        // Files named bad-*.json must be refused with a message naming the field.
        match (name.starts_with("bad-"), parsed) {
            (false, Ok(())) => {}
            (true, Err(e)) => {
                let field = name.trim_start_matches("bad-").trim_end_matches(".json");
                assert!(
                    e.contains(field),
                    "{name}: the error does not name `{field}`: {e}"
                );
            }
            (bad, r) => panic!(
                "{name}: expected {}, got {r:?}",
                if bad { "an error" } else { "success" }
            ),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 10000, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn mutated_payloads_never_panic(pick in any::<usize>(), ms in proptest::collection::vec(mutation(), 1..6)) {
        let wire = corpus("wire");
        let (_, bytes) = &wire[pick % wire.len()];
        let mutated = apply(bytes, &ms);
        let (mut agent, mut env) = fresh_cores();
        decode_everything("dscp/corpus/edge/0/1/mix", &mutated, &mut agent, &mut env);
    }

    #[test]
    fn mutated_scenarios_never_panic(pick in any::<usize>(), ms in proptest::collection::vec(mutation(), 1..4)) {
        let files = corpus("scenario");
        let (_, bytes) = &files[pick % files.len()];
        let Ok(text) = String::from_utf8(apply(bytes, &ms)) else { return Ok(()) };
        if let Ok(spec) = ScenarioSpec::from_json(&text) {
            // Keep what gets built small (a mutated size can ask for millions of agents).
            let small = match &spec.graph {
                common::protocol::scenario::GraphSpec::Edges { n, .. }
                | common::protocol::scenario::GraphSpec::Ring { n }
                | common::protocol::scenario::GraphSpec::Line { n } => *n <= 64,
                common::protocol::scenario::GraphSpec::Grid { rows, cols } => rows.saturating_mul(*cols) <= 64,
                common::protocol::scenario::GraphSpec::Prism { k } => *k <= 32,
                common::protocol::scenario::GraphSpec::RandomGeometric { n, .. } => *n <= 64,
            };
            let env_small = match &spec.environment {
                common::protocol::scenario::EnvSpec::PowerControl(p) => p.p_max <= 16,
                common::protocol::scenario::EnvSpec::PathPlanning(_) => true,
                common::protocol::scenario::EnvSpec::Tabular(t) => t.n_states * t.n_actions <= 64,
                common::protocol::scenario::EnvSpec::Custom(_) => true,
                    common::protocol::scenario::EnvSpec::Served(_) => true,
            };
            if small && env_small && spec.kappa_p <= 4 {
                let _ = spec.build();
            }
        }
    }

    #[test]
    fn wire_values_roundtrip_bit_exactly(iteration in any::<u64>(), step in any::<u64>(), state in 0usize..1000, reward in any::<f64>().prop_filter("finite", |r| r.is_finite()), t1 in any::<u64>(), t2 in any::<u64>()) {
        let o = Observation { iteration, step, state, reward: Some(reward), t1, t2, done: false, features: Default::default() };
        let back: Observation = decode("k", &encode("r", "env", &o), "r", "env").unwrap();
        prop_assert_eq!(back.reward.unwrap().to_bits(), reward.to_bits());
        prop_assert_eq!(back, o);
    }
}

/// Rewrites tests/corpus/wire from one real tiny-line iteration through the real encoder.
#[test]
#[ignore]
fn regenerate_wire_corpus() {
    let s = setup("tiny-line");
    let n = s.n();
    let mut agents: Vec<AgentCore> = (0..n).map(|i| AgentCore::new(s.clone(), i)).collect();
    let mut env = EnvCore::new(s.clone());
    let mut found: std::collections::BTreeMap<&str, Vec<u8>> = Default::default();
    let mut queue: std::collections::VecDeque<(Option<usize>, AgentInput)> = Default::default();
    let mut env_out = Vec::new();
    env.handle(EnvInput::Start(1), &mut env_out).unwrap();
    for i in 0..n {
        queue.push_back((Some(i), AgentInput::Start(1)));
    }
    let mut actions = Vec::new();
    loop {
        for o in env_out.drain(..) {
            if let EnvOutput::Observe { to, obs } = o {
                found
                    .entry("observation")
                    .or_insert_with(|| encode("corpus", "env", &obs));
                queue.push_back((Some(to), AgentInput::Observation(obs)));
            }
        }
        let Some((Some(i), input)) = queue.pop_front() else {
            if actions.is_empty() {
                break;
            }
            for (from, a) in actions.drain(..) {
                env.handle(EnvInput::Action { from, action: a }, &mut env_out)
                    .unwrap();
            }
            continue;
        };
        let mut out = Vec::new();
        agents[i].handle(input, &mut out).unwrap();
        for o in out {
            match o {
                AgentOutput::Act(a) => {
                    found
                        .entry("action")
                        .or_insert_with(|| encode("corpus", "agent/1", &a));
                    actions.push((i, a));
                }
                AgentOutput::Send(m) => {
                    let kind = m.body.kind();
                    if m.from == 0 {
                        found
                            .entry(kind)
                            .or_insert_with(|| encode("corpus", "agent/0", &m));
                    }
                    queue.push_back((Some(m.to), AgentInput::Neighbour(m)));
                }
                _ => {}
            }
        }
    }
    let a = &agents[1];
    found.insert(
        "status",
        encode(
            "corpus",
            "agent/1",
            &Status {
                iteration: 1,
                theta: a.theta().to_vec(),
                dropped: 0,
                duplicates: 0,
                peak_rss_mib: Some(12.5),
                leaving: false,
                join: None,
                moving: None,
            },
        ),
    );
    found.insert(
        "monitor",
        encode(
            "corpus",
            "agent/1",
            &Monitor {
                iteration: 1,
                theta_before: vec![0.0; s.dim()],
                theta_after: a.theta().to_vec(),
                estimates: a.estimates().as_slice().to_vec(),
            },
        ),
    );
    found.insert(
        "resend",
        encode(
            "corpus",
            "agent/1",
            &Resend {
                since: 1,
                want: None,
            },
        ),
    );
    found.insert(
        "control",
        encode(
            "corpus",
            "env",
            &Control {
                kind: common::protocol::wire::ControlKind::Go,
                scenario_hash: s.hash.clone(),
                start: 1,
                iterations: 10,
                monitor_every: 5,
                reason: None,
                decisions_possible: false,
                decisions: Vec::new(),
                released: Vec::new(),
                refused: Default::default(),
            },
        ),
    );
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("corpus/wire");
    for (kind, bytes) in found {
        std::fs::write(dir.join(format!("{kind}.json")), bytes).unwrap();
    }
}
