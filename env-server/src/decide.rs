//! Membership decisions during a deployed run (`--evict-after`): which agents are due for
//! eviction, the boundary the run is redone from, and the epochs after a decision.
//!
//! The boundary b. When the env-server decides, it has completed episode c and runs episode
//! c + 1 (or, c = T, waits for the final statuses). Every member acted in all of episode c,
//! so every member has completed iteration c - 1 (an agent acts in episode t only after its
//! iteration t - 1 is complete). If every remaining member has acted in episode c + 1, each
//! has completed iteration c: b = c + 1 (nothing completed is redone). Otherwise some may
//! still be waiting for the lost agent's messages of iteration c: b = c, and those that
//! completed it go back to the checkpoint before their last (kept while decisions are
//! possible). Right after an eviction at b, until episode b is complete, b stays the boundary
//! (everyone holds the state after b - 1 again); a join or leave decided at the end of
//! episode c (from c + 1) does not make c + 1 the boundary, and an eviction at c takes it
//! out and makes it again after (`Membership::decided`). No half-iteration with a lost agent's
//! contributions is used: every message carries its sender's generation and one computed
//! before a decision, for an iteration the decision redoes, is dropped (`is_current`).

use crate::*;
use common::protocol::membership::{EdgeChange, Join};
use common::protocol::wire::Wanted;

pub(crate) struct Decider {
    pub(crate) after: Duration,
}

impl Decider {
    /// `--evict-after S`: S must be a positive number of seconds below --patience, and the
    /// environment one whose model can change members.
    pub(crate) fn new(after: f64, patience: f64, base: &Setup) -> Result<Decider, String> {
        if !(after.is_finite() && after > 0.0) {
            return Err(format!(
                "--evict-after must be a positive number of seconds, got {after}"
            ));
        }
        if after >= patience {
            return Err(format!(
                "--evict-after {after} must be shorter than --patience {patience} (the run would abort before evicting)"
            ));
        }
        base.spec
            .check_changes_supported()
            .map_err(|e| format!("--evict-after: {e}"))?;
        Ok(Decider {
            after: Duration::from_secs_f64(after),
        })
    }

    /// The members of the epoch in flight whose process has been gone for `after`.
    pub(crate) fn due(&self, server: &Server, epoch: &Setup) -> Vec<usize> {
        server
            .left_at
            .keys()
            .copied()
            .filter(|&id| epoch.is_member(id) && self.gone_long(server, id))
            .collect()
    }

    /// Has agent `id`'s process been gone for `after` (`--evict-after`)?
    pub(crate) fn gone_long(&self, server: &Server, id: usize) -> bool {
        server
            .left_at
            .get(&id)
            .is_some_and(|at| at.elapsed() >= self.after)
    }

    /// When the next member of `epoch` falls due (None: nobody is gone).
    pub(crate) fn next_due(&self, server: &Server, epoch: &Setup) -> Option<Instant> {
        server
            .left_at
            .iter()
            .filter(|(id, _)| epoch.is_member(**id))
            .map(|(_, &at)| at + self.after)
            .min()
    }
}

/// The epochs of the scenario with `decisions` applied. Leaked: the telemetry's exact
/// evaluators borrow them for the rest of the process (a few per run).
/// Also writes them to `<out>/membership.jsonl` (one epoch per line: what
/// `dscp run --membership` replays).
pub(crate) fn epochs_after(
    base: &Arc<Setup>,
    decisions: &[Decision],
    out: &std::path::Path,
) -> Result<&'static EpochSetups, String> {
    let (e, m) = EpochSetups::decided(base.clone(), decisions).map_err(|e| e.to_string())?;
    let path = out.join("membership.jsonl");
    net::state::write_atomic(&path, m.to_jsonl().as_bytes())?;
    Ok(Box::leak(Box::new(e)))
}

/// One more decision (its `gen` is set here): the epochs after it (membership.jsonl
/// written); the server takes it (its decisions and generation) only if they can be made.
pub(crate) fn decide(
    server: &mut Server,
    base: &Arc<Setup>,
    out: &std::path::Path,
    d: Decision,
) -> Result<&'static EpochSetups, String> {
    let mut decisions = server.decisions.clone();
    decisions.push(Decision {
        gen: server.gen() + 1,
        ..d
    });
    let next = epochs_after(base, &decisions, out)?;
    server.decisions = decisions;
    server.out.gen = server.gen();
    server.universe = next.universe();
    Ok(next)
}

/// The boundary b a decision removing `leaving` takes effect at (see the module doc).
pub(crate) fn boundary(env: &EnvCore, decisions: &[Decision], leaving: &[usize]) -> u64 {
    let c = env.completed();
    // After an eviction at c + 1 every member went back to the state after c. Not after a
    // join or a leave decided at the end of episode c: members may still be in iteration c.
    if decisions
        .last()
        .is_some_and(|d| d.at == c + 1 && !d.requested)
    {
        return c + 1;
    }
    let all_acted = match env.wanted() {
        Some(w) if w.iteration == c + 1 => match w.what {
            Wanted::Action { step } => step > 0 || w.from.iter().all(|i| leaving.contains(i)),
            _ => false,
        },
        _ => false,
    };
    if all_acted {
        c + 1
    } else {
        c.max(1)
    }
}

/// A request to join from agent `id` with edges to `neighbours` (`agent --join`), while
/// iteration `flight` runs: kept until the next boundary, or refused at once with the reason
/// (told on `ctl/members`). `done`: the run has no iteration left to join.
pub(crate) fn ask_to_join(
    server: &mut Server,
    epochs: &EpochSetups,
    flight: u64,
    id: usize,
    (neighbours, theta): (Vec<usize>, Vec<f64>),
    done: bool,
) {
    if server
        .decisions
        .iter()
        .any(|d| d.join.iter().any(|j| j.id == id))
        || server.refused.contains_key(&id)
        || server
            .joining
            .get(&id)
            .is_some_and(|(l, _)| *l == neighbours)
    {
        return; // decided already (it is told again), or asked again
    }
    let refusal = if done {
        Some("the run has no iteration left to join".to_string())
    } else if server.evicted.contains(&id) {
        Some(format!(
            "agent {id} was removed from this run: a comeback under this id is refused"
        ))
    } else if epochs.at(flight).is_member(id) {
        Some(format!(
            "agent {id} is a member already (of iteration {flight})"
        ))
    } else if let Some(s) = epochs
        .all()
        .iter()
        .find(|s| s.first > flight && s.is_member(id))
    {
        Some(format!(
            "agent {id} joins at iteration {} by the scenario's schedule: start it without --join",
            s.first
        ))
    } else if neighbours.is_empty() {
        Some("a new agent needs at least one neighbour (--neighbours)".to_string())
    } else {
        None
    };
    match refusal {
        Some(why) => {
            tracing::warn!("env-server: refused agent {id}'s request to join: {why}");
            server.refused.insert(id, why);
        }
        None => {
            println!("env-server: agent {id} asks to join with edges to {neighbours:?}");
            server.joining.insert(id, (neighbours, theta));
        }
    }
}

/// The requests to join that can be decided at the boundary before iteration `at` (`next`:
/// the epoch it runs under, `leaving` about to leave it); the others are refused.
pub(crate) fn admissible(
    server: &mut Server,
    (at, next): (u64, &Setup),
    leaving: &[usize],
) -> Vec<Join> {
    let mut joins = Vec::new();
    for (id, (neighbours, theta)) in std::mem::take(&mut server.joining) {
        let bad = neighbours
            .iter()
            .find(|&&l| l == id || !next.is_member(l) || leaving.contains(&l));
        let twice = (1..neighbours.len()).any(|k| neighbours[..k].contains(&neighbours[k]));
        let d = next.dim();
        let bad_theta =
            !theta.is_empty() && (theta.len() != d || !theta.iter().all(|x| x.is_finite()));
        let why = match (bad, twice) {
            _ if bad_theta => Some(format!(
                "its initial theta has {} values, not {d} finite ones",
                theta.len()
            )),
            (Some(l), _) if *l == id => Some(format!("agent {id} names itself as a neighbour")),
            (Some(l), _) => Some(format!("neighbour {l} is not a member at iteration {at}")),
            (None, true) => Some(format!("a neighbour is named twice in {neighbours:?}")),
            (None, false) => None,
        };
        match why {
            Some(why) => {
                let j = Join {
                    id,
                    edges: vec![],
                    theta: None,
                };
                refuse(server, &[j], &why)
            }
            None => joins.push(Join {
                id,
                edges: neighbours.iter().map(|&l| (id, l)).collect(),
                theta: (!theta.is_empty()).then_some(theta),
            }),
        }
    }
    joins
}

/// Refuses the requests of `joins` with the reason (told on `ctl/members`).
pub(crate) fn refuse(server: &mut Server, joins: &[Join], why: &str) {
    for j in joins {
        tracing::warn!(
            "env-server: refused agent {}'s request to join: {why}",
            j.id
        );
        server.refused.insert(j.id, why.to_string());
    }
}

/// The requests to change edges that can be decided at the boundary before iteration `at`
/// (`next`: the epoch it runs under, `leaving` about to leave it), as one change of the
/// graph: for each member that asked, the edges to its old neighbours it no longer names are
/// removed and those to the new ones added. A request naming itself, a non-member or a
/// leaver, or a neighbour twice, is refused (in the log; the agent keeps its edges), as is
/// one that changes nothing. Whether the graph stays connected is checked with the decision.
pub(crate) fn movable(
    server: &mut Server,
    (at, next): (u64, &Setup),
    leaving: &[usize],
) -> (EdgeChange, Vec<usize>) {
    let mut change = EdgeChange::default();
    let mut movers = Vec::new();
    for (id, wanted) in std::mem::take(&mut server.moving) {
        if leaving.contains(&id) || !next.is_member(id) {
            continue; // it leaves anyway
        }
        let old = next.graph.neighbours(id);
        let bad = wanted
            .iter()
            .find(|&&l| l == id || !next.is_member(l) || leaving.contains(&l));
        let twice = (1..wanted.len()).any(|k| wanted[..k].contains(&wanted[k]));
        let why = match bad {
            Some(l) if *l == id => Some(format!("agent {id} names itself as a neighbour")),
            Some(l) => Some(format!(
                "neighbour {l} is not a member at iteration {at}, or leaves"
            )),
            None if twice => Some(format!("a neighbour is named twice in {wanted:?}")),
            None if wanted.is_empty() => Some("an agent needs at least one neighbour".into()),
            None => None,
        };
        if let Some(why) = why {
            tracing::warn!(
                "env-server: refused agent {id}'s request to change its neighbours: {why}"
            );
            continue;
        }
        // (A leaving neighbour's edge goes with the leave.)
        let staying: Vec<usize> = old
            .iter()
            .copied()
            .filter(|l| !leaving.contains(l))
            .collect();
        let mine = EdgeChange::moving(id, &staying, &wanted);
        if mine.is_empty() {
            // (Asked again by a restarted process after the move was made: nothing to do.)
            tracing::info!("env-server: agent {id} has the neighbours {wanted:?} already");
            continue;
        }
        // An edge two movers both drop (or both add) is changed once.
        for e in mine.remove {
            if !change.remove.contains(&e) {
                change.remove.push(e);
            }
        }
        for e in mine.add {
            if !change.add.contains(&e) {
                change.add.push(e);
            }
        }
        movers.push(id);
    }
    (change, movers)
}

/// Refuses the requests to change edges of `movers` with the reason (in the log).
pub(crate) fn refuse_moves(movers: &[usize], why: &str) {
    for id in movers {
        tracing::warn!("env-server: refused agent {id}'s request to change its neighbours: {why}");
    }
}

/// The decision after a completed episode t for agents that asked to leave, new agents that
/// asked to join and members that asked to change their edges: they are out (in, moved) from
/// iteration t + 1 on.
pub(crate) fn requested(
    t: u64,
    leave: Vec<usize>,
    join: Vec<Join>,
    (edges, movers): (EdgeChange, &[usize]),
) -> Decision {
    let mut cause = Vec::new();
    if !leave.is_empty() {
        cause.push(format!("left on request after iteration {t}: {leave:?}"));
    }
    if !movers.is_empty() {
        cause.push(format!(
            "agents {movers:?} changed their neighbours after iteration {t} (edges added {:?}, removed {:?})",
            edges.add, edges.remove
        ));
    }
    for j in &join {
        let with: Vec<usize> = j.edges.iter().map(|e| e.1).collect();
        cause.push(format!(
            "agent {} joined after iteration {t} with edges to {with:?}",
            j.id
        ));
    }
    Decision {
        gen: 0,
        at: t + 1,
        leave,
        join,
        edges: (!movers.is_empty()).then_some(edges),
        cause: cause.join("; "),
        requested: true,
    }
}
