//! Message faults and crashes in the in-process runner, through the same cores and the same
//! recovery as the deployment: seeded lost, duplicated and delayed messages, random delivery
//! order, and processes that die at a random message and restart from their last checkpoint
//! (asking their peers to resend). The result must be bit-identical to the clean run.
//! `run_to` lets each process begin its next iteration as soon as it completes one, as the
//! deployed processes do, so that crashes hit neighbours that are an iteration apart.

use common::model::rng::{self, Who};
use common::protocol::agent::{AgentCheckpoint, AgentCore, AgentInput, AgentOutput, DropKind};
use common::protocol::env_core::{EnvCore, EnvInput};
use common::protocol::scenario::Setup;
use common::protocol::wire::Peer;
use common::run::sim::{Crash, Faults, InProcess};
use dscp_tests::{clean_run as clean, spec, theta_bits};
use rand::Rng;
use std::sync::Arc;

fn setup_with(name: &str, kappa_p: u32, seed: u64) -> Arc<Setup> {
    let mut sp = spec(name);
    sp.kappa_p = kappa_p;
    sp.seed = seed;
    Arc::new(sp.build().unwrap())
}

#[test]
fn duplicated_messages_change_no_bit() {
    let s = setup_with("paper-path-planning", 2, 4);
    let reference = clean(&s, 150);
    let mut sim = InProcess::new(s.clone());
    sim.set_faults(Faults {
        duplicate: 0.2,
        seed: 77,
        ..Faults::default()
    });
    sim.set_reorder(Some(78));
    for _ in 0..150 {
        sim.run_iteration().unwrap();
    }
    let st = sim.stats();
    assert!(
        st.duplicated > 1000,
        "few duplicates were injected ({})",
        st.duplicated
    );
    // Every copy is dropped as a duplicate or as stale, and nothing else changes.
    assert!(
        st.dropped > 0 && st.dropped <= st.duplicated,
        "dropped {} of {} copies",
        st.dropped,
        st.duplicated
    );
    assert_eq!(
        st.recovery_rounds, 0,
        "nothing was lost, nothing needed resending"
    );
    assert_eq!(
        theta_bits(&sim),
        theta_bits(&reference),
        "duplicates changed the result"
    );
    println!(
        "{} duplicates injected, {} dropped by the cores, result bit-identical",
        st.duplicated, st.dropped
    );
}

#[test]
fn lost_delayed_and_duplicated_messages_are_recovered_bit_identically() {
    for (kappa_p, seed) in [(2, 5), (1, 6), (0, 7)] {
        let s = setup_with("paper-path-planning", kappa_p, seed);
        let reference = clean(&s, 120);
        let mut sim = InProcess::new(s.clone());
        sim.set_faults(Faults {
            drop: 0.05,
            duplicate: 0.05,
            delay: 0.1,
            seed: 100 + seed,
        });
        sim.set_reorder(Some(200 + seed));
        if kappa_p == 1 {
            sim.run_to(120).unwrap(); // processes an iteration apart
        } else {
            for _ in 0..120 {
                sim.run_iteration().unwrap();
            }
        }
        let st = sim.stats();
        assert!(
            st.lost > 500 && st.delayed > 500 && st.duplicated > 500,
            "{st:?}"
        );
        assert!(st.recovery_rounds > 0);
        assert_eq!(
            theta_bits(&sim),
            theta_bits(&reference),
            "kappa_p = {kappa_p}: the faults changed the result"
        );
        println!(
            "kappa_p = {kappa_p}: {} messages, {} lost, {} delayed, {} duplicated, {} recovery rounds ({} of them full): bit-identical",
            st.messages, st.lost, st.delayed, st.duplicated, st.recovery_rounds, st.full_rounds
        );
        // Targeted requests recover the losses: asking for everything is the rare last resort
        // (two fruitless rounds in a row, when a request or its answer was lost again).
        assert!(st.full_rounds * 20 <= st.recovery_rounds, "{st:?}");
    }
}

#[test]
fn heavy_loss_is_recovered_on_power_control() {
    let s = setup_with("power-control", 1, 3);
    let reference = clean(&s, 40);
    let mut sim = InProcess::new(s.clone());
    sim.set_faults(Faults {
        drop: 0.3,
        duplicate: 0.1,
        delay: 0.2,
        seed: 9,
    });
    for _ in 0..40 {
        sim.run_iteration().unwrap();
    }
    assert!(sim.stats().lost > 1000, "{:?}", sim.stats());
    assert_eq!(theta_bits(&sim), theta_bits(&reference));
}

/// One crash of `who` at a random message of a 30-iteration run, with random delivery order.
fn crash_case(
    s: &Arc<Setup>,
    reference: &[u64],
    total_messages: u64,
    who: Peer,
    case: u64,
    faults: bool,
) -> Result<(), String> {
    crash_together(s, reference, total_messages, &[who], case, faults)
}

/// The processes `who` all killed at the same random message of a 30-iteration run (each
/// restarts from its own last checkpoint, which may be an iteration apart from the others').
fn crash_together(
    s: &Arc<Setup>,
    reference: &[u64],
    total_messages: u64,
    who: &[Peer],
    case: u64,
    faults: bool,
) -> Result<(), String> {
    let mut r = rng::stream(case, Who::Graph, 1);
    let mut sim = InProcess::new(s.clone());
    sim.set_reorder(Some(case));
    if faults {
        sim.set_faults(Faults {
            drop: 0.02,
            duplicate: 0.02,
            delay: 0.05,
            seed: case,
        });
    }
    let at = r.random_range(1..total_messages);
    sim.set_crashes(
        who.iter()
            .map(|&who| Crash {
                after_messages: at,
                who,
            })
            .collect(),
    );
    // No barrier between iterations: a neighbour may be an iteration ahead of the crashed one.
    sim.run_to(30)
        .map_err(|e| format!("{who:?} crashed at message {at}: {e}"))?;
    if sim.stats().restarts != who.len() as u64 {
        return Err(format!(
            "the crash at message {at} did not happen ({} messages)",
            sim.stats().messages
        ));
    }
    if theta_bits(&sim) != reference {
        return Err(format!(
            "{who:?} crashed at message {at}: the result differs"
        ));
    }
    Ok(())
}

#[test]
fn a_crashed_agent_or_env_restarts_from_its_checkpoint_bit_identically() {
    let s = setup_with("paper-path-planning", 2, 11);
    let reference = clean(&s, 30);
    let messages = reference.stats().messages;
    let reference = theta_bits(&reference);
    let (mut tried, mut failed) = (0, Vec::new());
    for case in 0..300u64 {
        let who = if case % 3 == 0 {
            Peer::Env
        } else {
            Peer::Agent((case as usize * 7) % 10)
        };
        tried += 1;
        if let Err(e) = crash_case(&s, &reference, messages, who, case, case % 2 == 1) {
            failed.push(e);
        }
    }
    println!(
        "{tried} crash points tried (agents and env, half with message faults), {} failed",
        failed.len()
    );
    assert!(failed.is_empty(), "{failed:?}");
}

/// Correlated failures: every process at once (a power cut), the env-server with some agents,
/// and connected groups of agents (a host or a rack: a ball around a random agent), each at
/// a random message; the processes' checkpoints may be of two different iterations.
fn correlated_cases(s: &Arc<Setup>, cases: u64) -> Vec<String> {
    let reference = clean(s, 30);
    let messages = reference.stats().messages;
    let reference = theta_bits(&reference);
    let n = s.n();
    let mut failed = Vec::new();
    for case in 0..cases {
        let mut r = rng::stream(case, Who::Graph, 2);
        let mut who: Vec<Peer> = match case % 3 {
            0 => (0..n).map(Peer::Agent).collect(),
            _ => {
                let centre = r.random_range(0..n);
                let radius = r.random_range(0..=2);
                s.graph
                    .k_hop(centre, radius)
                    .into_iter()
                    .map(Peer::Agent)
                    .collect()
            }
        };
        if case % 3 != 2 {
            who.push(Peer::Env);
        }
        if let Err(e) = crash_together(s, &reference, messages, &who, 1000 + case, case % 2 == 1) {
            failed.push(e);
        }
    }
    failed
}

#[test]
fn processes_killed_together_resume_bit_identically() {
    let s = setup_with("paper-path-planning", 2, 21);
    let failed = correlated_cases(&s, 150);
    println!(
        "150 correlated crash points (all, env with groups, groups), {} failed",
        failed.len()
    );
    assert!(failed.is_empty(), "{failed:#?}");
}

#[test]
fn local_push_sum_processes_killed_together_resume_bit_identically() {
    let mut sp = spec("ring-20");
    sp.kappa_p = 1;
    sp.seed = 22;
    sp.estimates = common::protocol::estimates::EstimatesSpec::LocalPushSum { radius: None };
    let s = Arc::new(sp.build().unwrap());
    let failed = correlated_cases(&s, 60);
    assert!(failed.is_empty(), "{failed:#?}");
}

#[test]
fn several_crashes_in_one_run() {
    let s = setup_with("paper-path-planning", 1, 12);
    let reference = theta_bits(&clean(&s, 40));
    let mut sim = InProcess::new(s.clone());
    sim.set_faults(Faults {
        drop: 0.03,
        duplicate: 0.03,
        delay: 0.03,
        seed: 1,
    });
    let crashes = (0..12u64)
        .map(|k| Crash {
            after_messages: 1_000 + k * 1_900,
            who: if k % 4 == 0 {
                Peer::Env
            } else {
                Peer::Agent(k as usize % 10)
            },
        })
        .collect();
    sim.set_crashes(crashes);
    sim.run_to(40).unwrap();
    assert_eq!(sim.stats().restarts, 12, "{:?}", sim.stats());
    assert_eq!(theta_bits(&sim), reference);
}

#[test]
fn env_checkpoint_replays_its_last_episode() {
    let s = setup_with("paper-path-planning", 2, 13);
    let mut sim = InProcess::new(s.clone());
    for _ in 0..7 {
        sim.run_iteration().unwrap();
    }
    let c = sim.env().checkpoint();
    assert_eq!(c.completed, 7);
    let text = serde_json::to_string(&c).unwrap();
    let restored = EnvCore::restore(s.clone(), &serde_json::from_str(&text).unwrap()).unwrap();
    assert_eq!(restored.checkpoint(), c);
    // It answers resend requests for the last episode with the same observations.
    let (mut a, mut b) = (Vec::new(), Vec::new());
    let mut live = EnvCore::restore(s.clone(), &c).unwrap();
    live.handle(EnvInput::Resend { to: 3, since: 7 }, &mut a)
        .unwrap();
    let mut again = restored;
    again
        .handle(EnvInput::Resend { to: 3, since: 7 }, &mut b)
        .unwrap();
    assert!(!a.is_empty());
    assert_eq!(a, b);
    // A checkpoint whose actions do not fit the episode is refused with a reason.
    let mut bad = c.clone();
    bad.actions.pop();
    assert!(EnvCore::restore(s.clone(), &bad)
        .err()
        .unwrap()
        .contains("steps of iteration 7"));
    let mut bad = c;
    bad.actions[0].push(0);
    assert!(EnvCore::restore(s, &bad)
        .err()
        .unwrap()
        .contains("actions, expected 10"));
}

#[test]
fn resend_requests_from_strangers_are_dropped() {
    let s = setup_with("paper-path-planning", 2, 14);
    let mut agent = AgentCore::new(s.clone(), 0);
    let mut out = Vec::new();
    agent.handle(AgentInput::Start(1), &mut out).unwrap();
    out.clear();
    let stranger = (0..10)
        .find(|&j| j != 0 && !s.graph.are_neighbours(0, j))
        .unwrap();
    agent
        .handle(
            AgentInput::Resend {
                to: Peer::Agent(stranger),
                since: 1,
            },
            &mut out,
        )
        .unwrap();
    assert!(
        matches!(
            &out[..],
            [AgentOutput::Dropped {
                kind: DropKind::Invalid,
                ..
            }]
        ),
        "{out:?}"
    );
    out.clear();
    let friend = s.graph.neighbours(0)[0];
    agent
        .handle(
            AgentInput::Resend {
                to: Peer::Agent(friend),
                since: 1,
            },
            &mut out,
        )
        .unwrap();
    assert!(
        matches!(&out[..], [AgentOutput::Send(m)] if m.to == friend && m.body.kind() == "mix"),
        "{out:?}"
    );
}

#[test]
fn no_barrier_between_iterations_changes_no_bit() {
    let s = setup_with("paper-path-planning", 2, 11);
    let reference = theta_bits(&clean(&s, 30));
    for (order, faults) in [
        (None, None),
        (Some(3), None),
        (
            Some(4),
            Some(Faults {
                drop: 0.02,
                duplicate: 0.02,
                delay: 0.02,
                seed: 1,
            }),
        ),
    ] {
        let mut sim = InProcess::new(s.clone());
        sim.set_reorder(order);
        if let Some(f) = faults {
            sim.set_faults(f);
        }
        sim.run_to(30).unwrap();
        assert_eq!(
            theta_bits(&sim),
            reference,
            "order {order:?}, faults {faults:?}"
        );
    }
}

/// The localized push-sum (ring-20, kappa_p = 1, R = 2: balls of 5 agents) under message
/// faults and crash points of agents and the env: checkpoints hold one weight per ball and
/// resends rebuild each neighbour's entries; every run must end bit-identical to the clean one.
#[test]
fn local_push_sum_recovers_from_faults_and_crashes_bit_identically() {
    let mut sp = spec("ring-20");
    sp.kappa_p = 1;
    sp.seed = 13;
    sp.estimates = common::protocol::estimates::EstimatesSpec::LocalPushSum { radius: None };
    let s = Arc::new(sp.build().unwrap());
    let reference = clean(&s, 30);
    let messages = reference.stats().messages;
    let reference = theta_bits(&reference);
    let mut sim = InProcess::new(s.clone());
    sim.set_faults(Faults {
        drop: 0.05,
        duplicate: 0.05,
        delay: 0.1,
        seed: 14,
    });
    sim.set_reorder(Some(15));
    sim.run_to(30).unwrap();
    assert!(sim.stats().lost > 500, "{:?}", sim.stats());
    assert_eq!(
        theta_bits(&sim),
        reference,
        "message faults changed the result"
    );
    let mut failed = Vec::new();
    for case in 0..60u64 {
        let who = if case % 3 == 0 {
            Peer::Env
        } else {
            Peer::Agent((case as usize * 7) % 20)
        };
        if let Err(e) = crash_case(&s, &reference, messages, who, case, case % 2 == 1) {
            failed.push(e);
        }
    }
    assert!(failed.is_empty(), "{failed:?}");
    println!(
        "local push-sum: {} lost messages and 60 crash points, bit-identical",
        sim.stats().lost
    );
}

/// A checkpoint's record of what its iteration sent is checked like the rest of it: a wrong
/// shape is refused naming the field; a sound one lets the restored core answer a resend with
/// everything of that iteration (mix, every relay round, change; actions for the env).
#[test]
fn a_checkpoint_keeps_what_its_iteration_sent() {
    let s = setup_with("paper-path-planning", 2, 23);
    let mut sim = InProcess::new(s.clone());
    for _ in 0..3 {
        sim.run_iteration().unwrap();
    }
    let c = sim.agents()[3].checkpoint();
    let sent = c.sent.clone().expect("a completed iteration");
    let resend = |to: Peer| {
        let mut core = AgentCore::restore(s.clone(), c.clone()).unwrap();
        let mut out = Vec::new();
        core.handle(AgentInput::Resend { to, since: 3 }, &mut out)
            .unwrap();
        out
    };
    let to_env = resend(Peer::Env);
    assert_eq!(to_env.len(), sent.actions.len());
    assert!(
        to_env
            .iter()
            .zip(&sent.actions)
            .enumerate()
            .all(|(step, (o, &a))| matches!(
                o, AgentOutput::Act(x) if x.iteration == 3 && x.step == step as u64 && x.action == a
            )),
        "{to_env:?}"
    );
    let kinds: Vec<&str> = resend(Peer::Agent(4))
        .iter()
        .map(|o| match o {
            AgentOutput::Send(m) if m.iteration == 3 && m.to == 4 => m.body.kind(),
            _ => "other",
        })
        .collect();
    let mut expected = vec!["mix"];
    expected.extend(std::iter::repeat_n("relay", s.reward_radius() as usize));
    expected.push("delta");
    assert_eq!(kinds, expected);
    for (field, broken) in [
        ("core.sent.delta", {
            let mut c = c.clone();
            c.sent.as_mut().unwrap().delta.pop();
            c
        }),
        ("core.sent.breve", {
            let mut c = c.clone();
            c.sent.as_mut().unwrap().breve = common::model::params::Params::zeros(2, s.dim());
            c
        }),
        ("core.sent.p", {
            let mut c = c.clone();
            c.sent.as_mut().unwrap().p = common::protocol::estimates::Weights::One(-1.0);
            c
        }),
        ("core.sent", {
            let mut c = c.clone();
            c.sent.as_mut().unwrap().relays.clear();
            c
        }),
    ] {
        let e = AgentCore::restore(s.clone(), broken)
            .err()
            .expect("refused");
        assert!(e.contains(&format!("`{field}")), "{field}: {e}");
    }
}

/// The whole-deployment restart stall (docs/ARCHITECTURE.md): an agent restored an iteration
/// behind the env-server must get the rest of the env's completed episode from one targeted
/// request, not one observation per resend timeout (at the timer's 1 s bound, a 79-step
/// episode outlasted the env's 30 s patience). In a live episode the same request yields
/// just the observation asked for (the env is never ahead of an agent's action).
#[test]
fn one_targeted_request_brings_the_rest_of_a_completed_episode() {
    use common::protocol::env_core::EnvOutput;
    use common::protocol::wire::{Action, Want, Wanted};
    let s = setup_with("paper-path-planning", 2, 5);
    let n = s.n();
    let mut env = EnvCore::new(s.clone());
    let mut out = Vec::new();
    env.handle(EnvInput::Start(1), &mut out).unwrap();
    let want = |step| Want {
        iteration: 1,
        what: Wanted::Observation { step },
        from: vec![],
    };
    let observations = |out: &[EnvOutput], to: usize| -> Vec<u64> {
        out.iter()
            .filter_map(|o| match o {
                EnvOutput::Observe { to: t, obs } if *t == to => Some(obs.step),
                _ => None,
            })
            .collect()
    };
    // Live: at step 0, agent 3 asks for step 0 and gets exactly that.
    let mut asked = Vec::new();
    env.handle(
        EnvInput::Want {
            to: 3,
            want: want(0),
        },
        &mut asked,
    )
    .unwrap();
    assert_eq!(observations(&asked, 3), vec![0]);
    // Play the episode to its end.
    let steps = env.horizons().unwrap().steps();
    for step in 0..steps {
        out.clear();
        for i in 0..n {
            let a = Action {
                iteration: 1,
                step,
                action: 0,
            };
            env.handle(EnvInput::Action { from: i, action: a }, &mut out)
                .unwrap();
        }
    }
    assert_eq!(env.completed(), 1);
    // Completed: a request for step 2 brings steps 2..=T1+T2+1 at once.
    let mut asked = Vec::new();
    env.handle(
        EnvInput::Want {
            to: 3,
            want: want(2),
        },
        &mut asked,
    )
    .unwrap();
    assert_eq!(observations(&asked, 3), (2..=steps).collect::<Vec<_>>());
}

/// A learnt Q-hat baseline (reward profiles, beyond the paper) is part of each agent's
/// checkpoint: processes killed together resume bit-identically, the checkpoint survives JSON,
/// and one whose baseline does not fit the scenario is refused naming the field.
#[test]
fn a_learnt_baseline_survives_crashes_and_its_checkpoint_is_checked() {
    let mut sp = spec("paper-path-planning");
    sp.seed = 24;
    sp.q_baseline = common::learn::q_baseline::QBaseline::RewardProfiles { rate: 0.01 };
    let s = Arc::new(sp.build().unwrap());
    let failed = correlated_cases(&s, 30);
    assert!(failed.is_empty(), "{failed:#?}");
    let mut sim = InProcess::new(s.clone());
    for _ in 0..5 {
        sim.run_iteration().unwrap();
    }
    let c = sim.agents()[2].checkpoint();
    assert!(c.q_baseline.counts.iter().any(|&n| n > 0), "nothing learnt");
    let text = serde_json::to_string(&c).unwrap();
    assert_eq!(serde_json::from_str::<AgentCheckpoint>(&text).unwrap(), c);
    let mut broken = c.clone();
    broken.q_baseline.values.pop();
    let e = AgentCore::restore(s.clone(), broken)
        .err()
        .expect("refused");
    assert!(e.contains("`core.q_baseline`"), "{e}");
    let mut broken = c;
    broken.q_baseline.values[0] = f64::NAN;
    let e = AgentCore::restore(s, broken).err().expect("refused");
    assert!(e.contains("`core.q_baseline`"), "{e}");
}

/// A host makes each agent's checkpoint in the buffers of the one it no longer keeps
/// (`checkpoint_reusing`): the result must equal a fresh checkpoint, whatever shape the old
/// one had (before the first iteration, another agent's balls, a learnt baseline and Adam's
/// moments, the localized push-sum's weights per ball).
#[test]
fn a_checkpoint_made_in_an_old_ones_buffers_equals_a_fresh_one() {
    let mut sp = spec("ring-20");
    sp.kappa_p = 1;
    sp.seed = 31;
    sp.estimates = common::protocol::estimates::EstimatesSpec::LocalPushSum { radius: None };
    sp.q_baseline = common::learn::q_baseline::QBaseline::RewardProfiles { rate: 0.01 };
    sp.gradient_estimator = common::learn::estimator::GradientEstimator::EveryStep;
    sp.optimizer = common::learn::optimizer::Optimizer::Adam {
        beta1: 0.9,
        beta2: 0.999,
        epsilon: 1e-8,
    };
    let s = Arc::new(sp.build().unwrap());
    let mut sim = InProcess::new(s.clone());
    let mut olds: Vec<AgentCheckpoint> = sim.agents().iter().map(|a| a.checkpoint()).collect();
    for t in 1..=3 {
        sim.run_iteration().unwrap();
        let n = sim.agents().len();
        for (i, a) in sim.agents().iter().enumerate() {
            let fresh = a.checkpoint();
            assert_eq!(fresh.completed, t);
            for old in [&olds[i], &olds[(i + 7) % n]] {
                assert_eq!(a.checkpoint_reusing(Some(old.clone())), fresh, "agent {i}");
            }
        }
        olds = sim.agents().iter().map(|a| a.checkpoint()).collect();
    }
    assert!(olds
        .iter()
        .all(|c| c.sent.is_some() && !c.optimizer.is_empty()));
}

/// A membership decision taking effect at iteration b makes what the core holds for b stale
/// (sent under the generation before it); `drop_held_from(b)` hands those inputs back (the
/// agent shell counts them as stale) and only those.
#[test]
fn inputs_held_for_an_iteration_a_decision_redoes_are_handed_back() {
    let s = setup_with("paper-path-planning", 2, 14);
    let l = s.graph.neighbours(0)[0];
    // The mix agent l sends at the start of an iteration, dated iteration 2.
    let mut sender = AgentCore::new(s.clone(), l);
    let mut sent = Vec::new();
    sender.handle(AgentInput::Start(1), &mut sent).unwrap();
    let mix = sent
        .iter()
        .find_map(|o| match o {
            AgentOutput::Send(m) if m.to == 0 => Some(m.clone()),
            _ => None,
        })
        .expect("l's mix to agent 0");
    let early = common::protocol::wire::NeighbourMsg {
        iteration: 2,
        ..mix
    };
    let mut agent = AgentCore::new(s.clone(), 0);
    let mut out = Vec::new();
    agent.handle(AgentInput::Start(1), &mut out).unwrap();
    out.clear();
    agent
        .handle(AgentInput::Neighbour(early.clone()), &mut out)
        .unwrap();
    assert!(
        out.is_empty(),
        "an input of the next iteration is held: {out:?}"
    );
    assert!(agent.drop_held_from(3).is_empty(), "nothing held for 3");
    let stale = agent.drop_held_from(2);
    assert!(
        matches!(&stale[..], [AgentInput::Neighbour(m)] if m.from == l && m.iteration == 2),
        "{stale:?}"
    );
    assert!(agent.drop_held_from(2).is_empty(), "handed back once");
}
