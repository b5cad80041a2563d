//! A resend of the iteration before a membership boundary is what that iteration sent.
//!
//! A deployed agent switches to the next epoch as soon as it begins the epoch's first
//! iteration, while a neighbour may still be in the iteration before (it restarted from its
//! checkpoint, or lost a message): that neighbour asks again for the push-sum message, relays
//! and change of the old iteration. They must be answered as they were made under the old
//! epoch, its neighbours and its push-sum balls, not under the new ones. (Before the fix, a
//! resend was made with the new epoch's layout: the entries of the new balls, by the position
//! among the new neighbours, and a neighbour whose edge was removed was refused.)
//!
//! The check, for every agent of both epochs and every neighbour it had before the boundary:
//! the core restored from its checkpoint after the iteration before the boundary answers
//! `Resend` and `Want(Mix)` the same before and after `switch_epoch`, and the switched core's
//! checkpoint keeps that iteration's messages in the old epoch's rows (its own state is the
//! new epoch's: the processes checkpoint when an iteration completes, before a switch).

use common::protocol::agent::{AgentCheckpoint, AgentCore, AgentInput, AgentOutput, DropKind};
use common::protocol::env_core::{EnvCore, EnvInput, EnvOutput};
use common::protocol::epochs::EpochSetups;
use common::protocol::estimates::{estimated_ids, EstimatesSpec};
use common::protocol::membership::{Change, EdgeChange, Join, Membership};
use common::protocol::scenario::Setup;
use common::protocol::wire::{Peer, Want, Wanted};
use common::run::sim::InProcess;
use dscp_tests::spec;
use std::sync::Arc;

const BOUNDARY: u64 = 11;

/// What `core` sends in answer to `ask` (everything but the neighbours' messages is a bug).
fn answer(core: &mut AgentCore, ask: AgentInput) -> Vec<AgentOutput> {
    let mut out = Vec::new();
    core.handle(ask, &mut out)
        .expect("a resend request is not a driver error");
    out
}

fn restore(setup: &Arc<Setup>, c: &AgentCheckpoint) -> AgentCore {
    AgentCore::restore(setup.clone(), c.clone()).unwrap_or_else(|e| panic!("agent {}: {e}", c.id))
}

/// Ring of 20 with, at the boundary: edge (5, 6) replaced by (5, 7); agent 13 leaves and a
/// new id 20 joins between 12 and 14.
fn changes() -> Vec<Change> {
    vec![Change {
        at: BOUNDARY,
        leave: vec![13],
        join: vec![Join {
            id: 20,
            edges: vec![(20, 12), (20, 14)],
            theta: None,
        }],
        edges: Some(EdgeChange {
            add: vec![(5, 7)],
            remove: vec![(5, 6)],
        }),
    }]
}

/// ring-20 over 2 x BOUNDARY iterations with `changes()` (and `estimates`, if given): its
/// setup, membership and epochs.
fn ring_with_changes(estimates: Option<EstimatesSpec>) -> (Arc<Setup>, Membership, EpochSetups) {
    let mut sp = spec("ring-20");
    if let Some(e) = estimates {
        sp.estimates = e;
    }
    sp.iterations = 2 * BOUNDARY;
    sp.membership = changes();
    let setup = Arc::new(sp.build().unwrap());
    let m = sp.membership().unwrap();
    let epochs = EpochSetups::new(setup.clone(), &m).unwrap();
    (setup, m, epochs)
}

#[test]
fn a_resend_of_the_iteration_before_a_boundary_is_what_that_iteration_sent() {
    for estimates in [
        EstimatesSpec::LocalPushSum { radius: None },
        EstimatesSpec::default(),
    ] {
        let (setup, m, epochs) = ring_with_changes(Some(estimates));
        let (old, new) = (epochs.at(BOUNDARY - 1), epochs.at(BOUNDARY));
        let mut sim = InProcess::with_membership(&setup, &m).unwrap();
        sim.run_to(BOUNDARY - 1).unwrap();
        let (kp, est) = (setup.spec.kappa_p, setup.spec.estimates);
        let (mut pairs, mut lost_edges, mut new_rows) = (0, 0, 0);
        for c in sim.checkpoints() {
            let i = c.id;
            if !(old.is_member(i) && new.is_member(i)) {
                continue;
            }
            new_rows += usize::from(
                estimated_ids(&old.graph, est, kp, i) != estimated_ids(&new.graph, est, kp, i),
            );
            for &l in old.graph.neighbours(i) {
                pairs += 1;
                lost_edges += usize::from(!new.graph.neighbours(i).contains(&l));
                let asks = [
                    AgentInput::Resend {
                        to: Peer::Agent(l),
                        since: BOUNDARY - 1,
                    },
                    AgentInput::Want {
                        to: Peer::Agent(l),
                        want: Want {
                            iteration: BOUNDARY - 1,
                            what: Wanted::Mix,
                            from: vec![i],
                        },
                    },
                ];
                for ask in asks {
                    let sent = answer(&mut restore(old, &c), ask.clone());
                    assert!(
                        sent.iter().all(|o| matches!(o, AgentOutput::Send(_))),
                        "{est:?}, agent {i} to {l}: {sent:?}"
                    );
                    let mut switched = restore(old, &c);
                    switched.switch_epoch(new.clone()).unwrap();
                    assert_eq!(
                        answer(&mut switched, ask.clone()),
                        sent,
                        "{est:?}: agent {i} answers {ask:?} differently after the boundary"
                    );
                }
            }
            let mut switched = restore(old, &c);
            switched.switch_epoch(new.clone()).unwrap();
            let kept = switched.checkpoint();
            assert_eq!(
                kept.sent, c.sent,
                "{est:?}: agent {i}'s checkpoint after the switch"
            );
        }
        // The case is one where the new layout differs: removed edges, rows that changed.
        assert!(
            pairs == 38 && lost_edges == 4,
            "{est:?}: {pairs} pairs, {lost_edges} lost"
        );
        if matches!(est, EstimatesSpec::LocalPushSum { .. }) {
            assert!(new_rows >= 4, "{est:?}: {new_rows} agents hold other rows");
        }
    }
}

/// The env answers a leaver that is still finishing the iteration before the boundary (it
/// lost an observation) after the env switched to the new epoch, as it answered before the
/// switch; an id of the run that is no member is ignored as stale, an id outside the run
/// refused. (Before, every id outside the current epoch was refused: a nemesis trial saw 8
/// such rejections of a scripted leaver under message loss.)
#[test]
fn the_env_answers_a_leaver_finishing_the_iteration_before_the_boundary() {
    let (setup, m, epochs) = ring_with_changes(None);
    let (old, new) = (epochs.at(BOUNDARY - 1), epochs.at(BOUNDARY));
    let mut sim = InProcess::with_membership(&setup, &m).unwrap();
    sim.run_to(BOUNDARY - 1).unwrap();
    let c = sim.env().checkpoint();
    assert_eq!(c.completed, BOUNDARY - 1);
    let ask = |env: &mut EnvCore, to: usize| {
        let mut out = Vec::new();
        let since = BOUNDARY - 1;
        env.handle(EnvInput::Resend { to, since }, &mut out)
            .unwrap();
        out
    };
    let before = ask(&mut EnvCore::restore(old.clone(), &c).unwrap(), 13);
    assert!(
        !before.is_empty()
            && before
                .iter()
                .all(|o| matches!(o, EnvOutput::Observe { to: 13, .. })),
        "{before:?}"
    );
    let mut switched = EnvCore::restore(old.clone(), &c).unwrap();
    switched.switch_epoch(new.clone()).unwrap();
    assert_eq!(
        ask(&mut switched, 13),
        before,
        "the leaver after the switch"
    );
    // An id of the run that is no member (20, waiting to join) is ignored as stale (a
    // restarted one asks for everything once: a nemesis trial with an agent out under a
    // schedule counted such rejections); an id outside the run is invalid.
    let waiting = ask(&mut EnvCore::restore(old.clone(), &c).unwrap(), 20);
    assert!(
        matches!(&waiting[..], [EnvOutput::Dropped { kind: DropKind::Stale, reason }] if reason.contains("not a member")),
        "id 20 before its join: {waiting:?}"
    );
    for stranger in [21, 99] {
        let out = ask(&mut switched, stranger);
        assert!(
            matches!(&out[..], [EnvOutput::Dropped { kind: DropKind::Invalid, reason }] if reason.contains("not in the run")),
            "id {stranger}: {out:?}"
        );
    }
}

/// A former neighbour's request that arrives late (delayed by the network), after this agent
/// has gone two iterations past the boundary that removed their edge, asks for an iteration
/// it no longer holds: ignored as stale, not rejected as invalid (a nemesis trial with a live
/// move counted two such rejections). A request from an agent that was never a neighbour,
/// for an iteration held, is still invalid.
#[test]
fn a_late_resend_request_of_a_former_neighbour_is_stale_not_invalid() {
    let (setup, m, epochs) = ring_with_changes(None);
    let new = epochs.at(BOUNDARY + 1);
    let mut sim = InProcess::with_membership(&setup, &m).unwrap();
    sim.run_to(BOUNDARY + 1).unwrap();
    // Edge (5, 6) was removed at the boundary.
    let c = sim.checkpoints().into_iter().find(|c| c.id == 5).unwrap();
    let ask = |from: usize, since: u64| {
        let mut core = restore(new, &c);
        answer(
            &mut core,
            AgentInput::Resend {
                to: Peer::Agent(from),
                since,
            },
        )
    };
    let kinds = |out: Vec<AgentOutput>| -> Vec<DropKind> {
        out.into_iter()
            .filter_map(|o| match o {
                AgentOutput::Dropped { kind, .. } => Some(kind),
                _ => None,
            })
            .collect()
    };
    assert_eq!(
        kinds(ask(6, BOUNDARY - 1)),
        [DropKind::Stale],
        "the former neighbour"
    );
    assert_eq!(
        kinds(ask(15, BOUNDARY + 1)),
        [DropKind::Invalid],
        "a stranger"
    );
}
