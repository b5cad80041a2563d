//! Seeded mutation fuzzing (no new dependencies): the scenario parser and the agent and
//! environment cores must turn any input into an error or a counted drop, never a panic.

use common::model::rng::{stream, Who};
use common::protocol::agent::{AgentCore, AgentInput, AgentOutput};
use common::protocol::env_core::{EnvCore, EnvInput};
use common::protocol::scenario::ScenarioSpec;
use common::protocol::wire::{
    Action, Delta, Mix, NeighbourBody, NeighbourMsg, Observation, Relay, Report,
};
use dscp_tests::{scenario_path, setup};
use rand::Rng;
use std::sync::Arc;

#[test]
fn mutated_scenarios_never_panic() {
    let mut rng = stream(2024, Who::Graph, 1);
    let mut accepted = 0;
    for name in ["paper-path-planning", "power-control", "tiny-line"] {
        let text = std::fs::read_to_string(scenario_path(name)).unwrap();
        let bytes = text.as_bytes();
        for _ in 0..3000 {
            let mut b = bytes.to_vec();
            match rng.random_range(0..4) {
                0 => {
                    let k = rng.random_range(0..b.len());
                    b[k] = rng.random_range(32..127);
                }
                1 => b.truncate(rng.random_range(0..b.len())),
                2 => {
                    // Replace a digit run with an extreme number.
                    let k = rng.random_range(0..b.len());
                    if b[k].is_ascii_digit() {
                        let extreme =
                            ["-1", "0", "1e308", "99999999999999999999", "-0.0", "1e-320"]
                                [rng.random_range(0..6)];
                        b.splice(k..k + 1, extreme.bytes());
                    }
                }
                _ => {
                    let k = rng.random_range(0..b.len());
                    b.remove(k);
                }
            }
            let Ok(s) = String::from_utf8(b) else {
                continue;
            };
            if let Ok(spec) = ScenarioSpec::from_json(&s) {
                // Building may fail, but must not panic (huge graphs are refused by size
                // only if they are invalid; keep the fuzzed sizes small).
                let small = match &spec.graph {
                    common::protocol::scenario::GraphSpec::Edges { n, .. }
                    | common::protocol::scenario::GraphSpec::Ring { n }
                    | common::protocol::scenario::GraphSpec::Line { n } => *n <= 64,
                    common::protocol::scenario::GraphSpec::Grid { rows, cols } => rows * cols <= 64,
                    common::protocol::scenario::GraphSpec::Prism { k } => *k <= 32,
                    common::protocol::scenario::GraphSpec::RandomGeometric { n, .. } => *n <= 64,
                };
                let env_small = match &spec.environment {
                    common::protocol::scenario::EnvSpec::PowerControl(p) => p.p_max <= 16,
                    common::protocol::scenario::EnvSpec::PathPlanning(_) => true,
                    common::protocol::scenario::EnvSpec::Tabular(t) => {
                        t.n_states * t.n_actions <= 64
                    }
                    common::protocol::scenario::EnvSpec::Custom(_) => true,
                    common::protocol::scenario::EnvSpec::Served(_) => true,
                };
                if small && env_small {
                    accepted += spec.build().is_ok() as usize;
                }
            }
        }
    }
    assert!(
        accepted > 100,
        "almost no mutant parsed: the fuzzer is not exercising build()"
    );
}

/// A random message for agent `to`, near iteration `t`, often plausible, sometimes not.
fn random_input(
    rng: &mut common::model::rng::Stream,
    n: usize,
    d: usize,
    to: usize,
    t: u64,
) -> AgentInput {
    let iteration = t + rng.random_range(0..3) - 1;
    let from = rng.random_range(0..n + 2);
    let len = |rng: &mut common::model::rng::Stream, ok: usize| {
        if rng.random_bool(0.8) {
            ok
        } else {
            rng.random_range(0..ok + 3)
        }
    };
    let val = |rng: &mut common::model::rng::Stream| {
        if rng.random_bool(0.05) {
            f64::NAN
        } else if rng.random_bool(0.05) {
            f64::INFINITY
        } else {
            rng.random_range(-3.0..3.0)
        }
    };
    match rng.random_range(0..4) {
        0 => AgentInput::Observation(Observation {
            iteration,
            step: rng.random_range(0..40),
            state: rng.random_range(0..16),
            reward: if rng.random_bool(0.9) {
                Some(val(rng))
            } else {
                None
            },
            t1: rng.random_range(0..10),
            t2: rng.random_range(0..30),
            done: rng.random_bool(0.1),
            features: Default::default(),
        }),
        k => {
            let body = match k {
                1 => {
                    let l = len(rng, n * d);
                    NeighbourBody::Mix(Mix {
                        p: val(rng),
                        breve: (0..l).map(|_| val(rng)).collect::<Vec<_>>().into(),
                    })
                }
                2 => NeighbourBody::Relay(Relay {
                    round: rng.random_range(0..5),
                    reports: (0..rng.random_range(0..5))
                        .map(|_| Report {
                            origin: rng.random_range(0..n + 1),
                            snapshot: if rng.random_bool(0.5) {
                                Some((rng.random_range(0..15), rng.random_range(0..4)))
                            } else {
                                None
                            },
                            rewards: (0..rng.random_range(0..30))
                                .map(|_| val(rng))
                                .collect::<Vec<_>>()
                                .into(),
                            earlier: (0..rng.random_range(0..3))
                                .map(|_| (rng.random_range(0..15), rng.random_range(0..4)))
                                .collect::<Vec<_>>()
                                .into(),
                            // Vectors where the model answers states: refused.
                            features: (0..rng.random_range(0..2) * 3)
                                .map(|_| val(rng))
                                .collect::<Vec<_>>()
                                .into(),
                            // Critic values where the scenario has no critic: refused.
                            values: (0..rng.random_range(0..2) * 4)
                                .map(|_| val(rng))
                                .collect::<Vec<_>>()
                                .into(),
                        })
                        .collect(),
                }),
                _ => {
                    let l = len(rng, d);
                    NeighbourBody::Delta(Delta {
                        delta: (0..l).map(|_| val(rng)).collect::<Vec<_>>().into(),
                    })
                }
            };
            AgentInput::Neighbour(NeighbourMsg {
                iteration,
                from,
                to: if rng.random_bool(0.9) { to } else { from },
                body,
            })
        }
    }
}

#[test]
fn random_inputs_never_panic_the_cores() {
    let s = setup("paper-path-planning");
    let (n, d) = (s.n(), s.dim());
    let mut rng = stream(7, Who::Graph, 2);
    let mut dropped = 0;
    for trial in 0..20 {
        let mut agent = AgentCore::new(Arc::clone(&s), trial % n);
        let mut out = Vec::new();
        agent.handle(AgentInput::Start(1), &mut out).unwrap();
        for _ in 0..5000 {
            let input = random_input(&mut rng, n, d, agent.id(), 1);
            agent.handle(input, &mut out).unwrap();
            let _ = agent.waiting_for();
        }
        dropped += out
            .iter()
            .filter(|o| matches!(o, AgentOutput::Dropped { .. }))
            .count();
        let mut env = EnvCore::new(Arc::clone(&s));
        let mut eout = Vec::new();
        env.handle(EnvInput::Start(1), &mut eout).unwrap();
        for _ in 0..2000 {
            let a = Action {
                iteration: rng.random_range(0..3),
                step: rng.random_range(0..4),
                action: rng.random_range(0..5),
            };
            env.handle(
                EnvInput::Action {
                    from: rng.random_range(0..n + 2),
                    action: a,
                },
                &mut eout,
            )
            .unwrap();
        }
    }
    assert!(
        dropped > 10_000,
        "the fuzzed inputs were not rejected as expected ({dropped} drops)"
    );
}

/// The short run of `launch/fuzz.sh`'s first part (`dscp fuzz cores`; the campaign of 10^6
/// inputs: docs/TESTING.md): mutants of every key kind, the served model's replies
/// included, into live runs of the cores, none making a core panic or fail, and the
/// mutants reaching past the decoders to the shells' and the cores' own checks.
#[test]
fn mutants_of_every_key_kind_reach_every_check_and_nothing_panics() {
    let dscp = dscp_tests::deploy::bin_dir().join("dscp");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let kinds = [
        "obs",
        "obs-batch",
        "edge/mix",
        "edge/relay",
        "edge/delta",
        "resend",
        "ctl/go",
        "ctl/members",
        "act",
        "act-batch",
        "status",
        "status/join",
        "status/move",
        "monitor",
    ];
    for (scenario, extra, more) in [
        ("scenarios/paper-path-planning.json", &[][..], None),
        (
            "examples/served/sensor-scheduling-served.json",
            &["--reference", "scenarios/sensor-scheduling.json"][..],
            Some("model-reply"),
        ),
    ] {
        let out = std::process::Command::new(&dscp)
            .current_dir(&root)
            .args([
                "fuzz",
                "cores",
                "--scenario",
                scenario,
                "--inputs",
                "40000",
                "--fuzz-seed",
                "5",
            ])
            .args(extra)
            .output()
            .expect("dscp runs");
        let report = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "{scenario}: {report}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(report.contains("panics 0, core errors 0"), "{report}");
        // "<kind> (<count>): <outcome> <n>; <outcome> <n>; ..."
        let line = |kind: &str| -> (u64, Vec<(String, u64)>) {
            let l = report
                .lines()
                .find(|l| l.starts_with(&format!("{kind} (")))
                .unwrap_or_else(|| panic!("{scenario}: no mutant of {kind}:\n{report}"));
            let (head, rest) = l.split_once("): ").expect("a kind line");
            let count = head.rsplit_once('(').unwrap().1.parse().unwrap();
            let groups = rest
                .split("; ")
                .map(|g| {
                    let (name, n) = g.rsplit_once(' ').unwrap();
                    (name.to_string(), n.parse().unwrap())
                })
                .collect();
            (count, groups)
        };
        let count = |groups: &[(String, u64)], prefix: &str| -> u64 {
            groups
                .iter()
                .filter(|(g, _)| g.starts_with(prefix))
                .map(|(_, n)| n)
                .sum()
        };
        for k in kinds.iter().copied().chain(more) {
            let (n, groups) = line(k);
            assert!(n > 500, "{scenario}: kind {k} barely fuzzed:\n{report}");
            let refused = count(&groups, "decoding refused")
                + count(&groups, "refused")
                + count(&groups, "join refused")
                + count(&groups, "move refused");
            assert!(
                refused > 0,
                "{scenario}: no mutant of {k} refused:\n{report}"
            );
        }
        // Past the decoder: each core's own checks saw mutants, and refused some.
        for k in [
            "obs",
            "edge/mix",
            "edge/relay",
            "edge/delta",
            "act",
            "obs-batch",
            "act-batch",
        ] {
            let (_, groups) = line(k);
            assert!(
                count(&groups, "dropped by the core (Invalid)") > 0,
                "{scenario}: no {k} mutant reached the core's checks:\n{report}"
            );
        }
    }
}
