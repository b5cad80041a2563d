//! Membership as data: who takes part in a run and how they are connected, epoch by epoch.
//!
//! An epoch is (first iteration t, members, edges among them). Changes happen only at
//! iteration boundaries: every core runs iteration t - 1 under one epoch and iteration t under
//! the next, so no iteration mixes two graphs. A run's epochs come from the scenario's
//! `membership` schedule (scripted changes) or from a recorded log (`membership.jsonl`, one
//! epoch per line), which `dscp run --membership FILE` replays.
//!
//! Ids are global and never reused for another agent: the universe of a run is 0..U, U = one
//! more than the largest id that is ever a member (the scenario's N, or a join beyond it). An
//! id that is not a member of the current epoch is an isolated vertex of the epoch's graph:
//! nothing reads it (no edge, no reward scope, no push-sum ball contains it).

use crate::model::graph::{Graph, GraphError};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

/// A scripted change, applied at the boundary before iteration `at` (`at` >= 2: iteration 1
/// runs under the scenario's graph).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Change {
    pub at: u64,
    /// Members that leave (for good: their ids are not members afterwards, until a join).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub leave: Vec<usize>,
    /// New members (an id beyond the scenario's N, or a former member), each with its edges.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub join: Vec<Join>,
    /// Edges added and removed among members that stay.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub edges: Option<EdgeChange>,
}

/// One agent joining, with its edges to members (each edge names the new id).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Join {
    pub id: usize,
    pub edges: Vec<(usize, usize)>,
    /// theta_i to start from (`agent --join --initial-theta FILE`); absent: 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta: Option<Vec<f64>>,
}

/// Edges added and removed at a change.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EdgeChange {
    #[serde(default)]
    pub add: Vec<(usize, usize)>,
    #[serde(default)]
    pub remove: Vec<(usize, usize)>,
}

impl EdgeChange {
    /// The change that gives agent `id` the neighbours `wanted` in place of `old` (a move):
    /// the edges to the old neighbours it no longer names removed, those to the new ones added.
    pub fn moving(id: usize, old: &[usize], wanted: &[usize]) -> EdgeChange {
        let edge = |l: usize| (id.min(l), id.max(l));
        EdgeChange {
            remove: old
                .iter()
                .filter(|l| !wanted.contains(l))
                .map(|&l| edge(l))
                .collect(),
            add: wanted
                .iter()
                .filter(|l| !old.contains(l))
                .map(|&l| edge(l))
                .collect(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.add.is_empty() && self.remove.is_empty()
    }
}

/// One epoch: the members and their edges from iteration `first` on (a line of
/// `membership.jsonl`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Epoch {
    /// The first iteration of this epoch.
    pub first: u64,
    /// Sorted ids.
    pub members: Vec<usize>,
    /// Undirected edges (a < b), sorted.
    pub edges: Vec<(usize, usize)>,
    /// Why the epoch began ("scenario", "scripted", "evicted 4 after 30 s", ...).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub cause: String,
    /// The theta of agents that join at `first` with one of their own (the others start
    /// from 0).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub start_theta: BTreeMap<usize, Vec<f64>>,
}

/// A change the env-server decided during a deployed run (not scripted): `leave` are no
/// longer members from iteration `at` on, `join` are new members from `at` on (a live join:
/// `agent --join`). Decisions are numbered by `gen` (1, 2, ...); every
/// message of a deployed run carries the number of decisions its sender knew (its
/// generation), so that one computed before a decision, for an iteration the decision redoes,
/// is never used (`is_current`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Decision {
    pub gen: u32,
    pub at: u64,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub leave: Vec<usize>,
    /// New agents admitted at `at`, each with its edges to members (ids beyond the universe
    /// so far grow it: nothing before `at` reads them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub join: Vec<Join>,
    /// Edges changed among members that stay, on their request (`agent --move-at`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub edges: Option<EdgeChange>,
    /// Why ("evicted: its process was gone for 5 s", ...): the cause of the new epoch.
    pub cause: String,
    /// The agents removed asked to leave (SIGTERM, `--leave-at`): they finish their last
    /// iteration and send their final status, instead of being refused as after an eviction.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub requested: bool,
}

/// The edges of `edges` that name none of `ids`.
fn not_naming(edges: &[(usize, usize)], ids: &BTreeSet<usize>) -> Vec<(usize, usize)> {
    edges
        .iter()
        .copied()
        .filter(|(a, b)| !ids.contains(a) && !ids.contains(b))
        .collect()
}

/// Whether a message for iteration `t`, sent at generation `sent_gen`, is valid at
/// generation `gen` (the first `gen` of `decisions`): no decision the sender did not know
/// redoes iteration t. A message from a later generation than the receiver's is not current
/// either (the receiver has yet to learn that decision).
pub fn is_current(decisions: &[Decision], gen: u32, sent_gen: u32, t: u64) -> bool {
    if sent_gen > gen {
        return false;
    }
    decisions
        .iter()
        .filter(|d| d.gen > sent_gen && d.gen <= gen)
        .all(|d| t < d.at)
}

/// What is wrong with a membership schedule or log, naming the change and the id.
#[derive(Clone, Debug, PartialEq)]
pub struct MembershipError {
    /// Where: `membership[2].join[0]`, `membership.jsonl line 3`, ...
    pub at: String,
    pub message: String,
}

impl fmt::Display for MembershipError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.at, self.message)
    }
}

impl std::error::Error for MembershipError {}

fn fail(at: impl Into<String>, message: impl Into<String>) -> MembershipError {
    MembershipError {
        at: at.into(),
        message: message.into(),
    }
}

fn norm((a, b): (usize, usize)) -> (usize, usize) {
    (a.min(b), a.max(b))
}

impl Epoch {
    /// The epoch of a scenario's own graph: every agent 0..N, from iteration 1.
    pub fn initial(graph: &Graph) -> Epoch {
        Epoch {
            first: 1,
            members: (0..graph.n()).collect(),
            edges: graph.edges(),
            cause: "scenario".into(),
            start_theta: BTreeMap::new(),
        }
    }

    pub fn is_member(&self, id: usize) -> bool {
        self.members.binary_search(&id).is_ok()
    }

    /// The epoch after `change`, checked: a leave of a non-member, a join of a member, an
    /// edge to a non-member, a removed edge that is not there are errors naming the change.
    pub fn apply(&self, change: &Change, at: &str) -> Result<Epoch, MembershipError> {
        let mut members: BTreeSet<usize> = self.members.iter().copied().collect();
        let mut edges: BTreeSet<(usize, usize)> = self.edges.iter().copied().collect();
        for (k, &id) in change.leave.iter().enumerate() {
            if !members.remove(&id) {
                return Err(fail(
                    format!("{at}.leave[{k}]"),
                    format!("agent {id} is not a member at iteration {}", change.at),
                ));
            }
            edges.retain(|&(a, b)| a != id && b != id);
        }
        for (k, j) in change.join.iter().enumerate() {
            if !members.insert(j.id) {
                return Err(fail(
                    format!("{at}.join[{k}]"),
                    format!(
                        "agent {} is already a member at iteration {}",
                        j.id, change.at
                    ),
                ));
            }
        }
        let check_edge = |e: (usize, usize), at: String| -> Result<(), MembershipError> {
            if e.0 == e.1 {
                return Err(fail(at, format!("edge ({}, {}) is a self-loop", e.0, e.1)));
            }
            for id in [e.0, e.1] {
                if !members.contains(&id) {
                    return Err(fail(
                        at,
                        format!(
                            "edge ({}, {}) names agent {id}, which is not a member at iteration {}",
                            e.0, e.1, change.at
                        ),
                    ));
                }
            }
            Ok(())
        };
        for (k, j) in change.join.iter().enumerate() {
            for (m, &e) in j.edges.iter().enumerate() {
                let where_ = format!("{at}.join[{k}].edges[{m}]");
                if e.0 != j.id && e.1 != j.id {
                    return Err(fail(
                        where_,
                        format!(
                            "edge ({}, {}) does not name the joining agent {}",
                            e.0, e.1, j.id
                        ),
                    ));
                }
                check_edge(e, where_.clone())?;
                if !edges.insert(norm(e)) {
                    return Err(fail(
                        where_,
                        format!("edge ({}, {}) is there already", e.0, e.1),
                    ));
                }
            }
        }
        if let Some(ec) = &change.edges {
            for (m, &e) in ec.remove.iter().enumerate() {
                if !edges.remove(&norm(e)) {
                    return Err(fail(
                        format!("{at}.edges.remove[{m}]"),
                        format!(
                            "edge ({}, {}) is not in the graph at iteration {}",
                            e.0, e.1, change.at
                        ),
                    ));
                }
            }
            for (m, &e) in ec.add.iter().enumerate() {
                let where_ = format!("{at}.edges.add[{m}]");
                check_edge(e, where_.clone())?;
                if !edges.insert(norm(e)) {
                    return Err(fail(
                        where_,
                        format!("edge ({}, {}) is there already", e.0, e.1),
                    ));
                }
            }
        }
        if members.is_empty() {
            return Err(fail(at, "no member would be left"));
        }
        Ok(Epoch {
            first: change.at,
            members: members.into_iter().collect(),
            edges: edges.into_iter().collect(),
            cause: String::new(),
            start_theta: change
                .join
                .iter()
                .filter_map(|j| Some((j.id, j.theta.clone()?)))
                .collect(),
        })
    }

    /// The epoch's graph over the universe 0..u: non-members are isolated vertices, and the
    /// graph may be disconnected (each component runs on as a problem of its own).
    pub fn graph(&self, u: usize) -> Result<Graph, GraphError> {
        Graph::epoch(u, &self.edges)
    }

    /// The components of the epoch's graph among its members, each sorted, in order of
    /// their smallest id.
    pub fn components(&self, graph: &Graph) -> Vec<Vec<usize>> {
        let mut seen = BTreeSet::new();
        let mut out = Vec::new();
        for &m in &self.members {
            if seen.contains(&m) {
                continue;
            }
            let c = graph.component(m);
            seen.extend(c.iter().copied());
            out.push(c);
        }
        out
    }
}

/// The epochs of a run, in order; `epochs[0].first` = 1.
#[derive(Clone, Debug, PartialEq)]
pub struct Membership {
    epochs: Vec<Epoch>,
}

impl Membership {
    /// A fixed membership: the scenario's graph for the whole run.
    pub fn fixed(graph: &Graph) -> Membership {
        Membership {
            epochs: vec![Epoch::initial(graph)],
        }
    }

    /// The scenario's graph changed by a scripted schedule, checked change by change.
    pub fn scripted(graph: &Graph, changes: &[Change]) -> Result<Membership, MembershipError> {
        let mut m = Membership::fixed(graph);
        for (k, c) in changes.iter().enumerate() {
            let at = format!("membership[{k}]");
            m.push(c, &at, "scripted")?;
        }
        Ok(m)
    }

    /// The scenario's schedule with the env-server's decisions applied in order: each keeps
    /// the epochs before its boundary, removes its ids from the epoch that iteration `at` ran
    /// under, and applies the schedule's later changes again without the removed ids (their
    /// leaves, edges and comebacks dropped: an evicted id does not come back).
    pub fn decided(
        graph: &Graph,
        changes: &[Change],
        decisions: &[Decision],
    ) -> Result<Membership, MembershipError> {
        let mut m = Membership::scripted(graph, changes)?;
        let mut gone: BTreeSet<usize> = BTreeSet::new();
        let mut evicted: BTreeSet<usize> = BTreeSet::new();
        for (k, d) in decisions.iter().enumerate() {
            let at = format!("decision {} (generation {})", k + 1, d.gen);
            if d.at < 1 {
                return Err(fail(
                    at,
                    "a decision's boundary must be iteration 1 or later",
                ));
            }
            // Decisions taken before this one at a later boundary (a join or a leave decided
            // at the end of episode c, then an eviction that redoes iteration c because the
            // evicted agent's neighbours still wait for its messages of c): this one takes
            // them out of the epochs, and they are made again after it without the ids it
            // removed, in the order of their boundaries.
            let mut later: Vec<&Decision> = decisions[..k].iter().filter(|e| e.at > d.at).collect();
            later.sort_by_key(|e| e.at);
            let joins_later = |id: usize| later.iter().any(|e| e.join.iter().any(|j| j.id == id));
            m.decide(d, &at, (&mut gone, &mut evicted), changes, &joins_later)?;
            let removed: BTreeSet<usize> = d.leave.iter().copied().collect();
            for e in later {
                let again = Decision {
                    leave: e
                        .leave
                        .iter()
                        .copied()
                        .filter(|i| !removed.contains(i))
                        .collect(),
                    join: without(
                        &Change {
                            at: e.at,
                            join: e.join.clone(),
                            ..Change::default()
                        },
                        &removed,
                    )
                    .join,
                    edges: e.edges.as_ref().map(|c| EdgeChange {
                        add: not_naming(&c.add, &removed),
                        remove: not_naming(&c.remove, &removed),
                    }),
                    ..e.clone()
                };
                let no_moves = again.edges.as_ref().is_none_or(EdgeChange::is_empty);
                if again.leave.is_empty() && again.join.is_empty() && no_moves {
                    continue; // (nothing of it left)
                }
                let at = format!("{at}, then decision (generation {}) again", e.gen);
                m.decide(&again, &at, (&mut gone, &mut evicted), changes, &|_| false)?;
            }
        }
        Ok(m)
    }

    /// Applies one decision: keeps the epochs before its boundary, removes its ids from the
    /// epoch that iteration `at` ran under, adds its joins, and applies the schedule's later
    /// changes again without the ids gone. An id to remove that is no member at `at` is
    /// skipped when `joins_later(id)` (a joiner removed before its join, made again later,
    /// takes effect: the caller drops that join).
    fn decide(
        &mut self,
        d: &Decision,
        at: &str,
        (gone, evicted): (&mut BTreeSet<usize>, &mut BTreeSet<usize>),
        changes: &[Change],
        joins_later: &dyn Fn(usize) -> bool,
    ) -> Result<(), MembershipError> {
        let m = self;
        let mut next = m.at(d.at).clone();
        // The thetas joiners brought belong to the boundary their epoch began at: kept when
        // this decision is taken at that same boundary (an eviction that redoes the joiners'
        // first iteration), dropped at a later one.
        if next.first != d.at {
            next.start_theta.clear();
        }
        for &id in &d.leave {
            if !next.is_member(id) && !joins_later(id) {
                return Err(fail(
                    at,
                    format!("agent {id} is not a member at iteration {}", d.at),
                ));
            }
            next.members.retain(|&x| x != id);
            next.edges.retain(|&(a, b)| a != id && b != id);
            next.start_theta.remove(&id);
            gone.insert(id);
            if !d.requested {
                evicted.insert(id);
            }
        }
        if next.members.is_empty() {
            return Err(fail(at, format!("no member left from iteration {}", d.at)));
        }
        if let Some(j) = d.join.iter().find(|j| evicted.contains(&j.id)) {
            return Err(fail(
                at,
                format!(
                    "agent {} was evicted by a decision: it cannot join again",
                    j.id
                ),
            ));
        }
        if !d.join.is_empty() {
            let change = Change {
                at: d.at,
                join: d.join.clone(),
                ..Change::default()
            };
            next = next.apply(&change, at)?;
            for j in &d.join {
                gone.remove(&j.id);
            }
        }
        if let Some(edges) = d.edges.as_ref().filter(|c| !c.is_empty()) {
            let change = Change {
                at: d.at,
                edges: Some(edges.clone()),
                ..Change::default()
            };
            next = next.apply(&change, &format!("{at}.edges"))?;
        }
        next.first = d.at;
        next.cause = d.cause.clone();
        m.epochs.retain(|e| e.first < d.at);
        m.epochs.push(next);
        for (c, change) in changes.iter().enumerate().filter(|(_, c)| c.at > d.at) {
            let kept = without(change, gone);
            let empty = Change {
                at: change.at,
                ..Change::default()
            };
            if kept != empty {
                m.push(&kept, &format!("membership[{c}] after {at}"), "scripted")?;
            }
        }
        Ok(())
    }

    /// Appends the epoch that `change` makes from the last one (a change must come after the
    /// last epoch began).
    pub fn push(
        &mut self,
        change: &Change,
        at: &str,
        cause: &str,
    ) -> Result<&Epoch, MembershipError> {
        let last = self.epochs.last().expect("at least one epoch");
        if change.at <= last.first {
            return Err(fail(
                format!("{at}.at"),
                format!(
                    "iteration {} is not after the start of the epoch before (iteration {}): \
                     changes must be in order, one per boundary, and not before iteration 2",
                    change.at, last.first
                ),
            ));
        }
        let mut next = last.apply(change, at)?;
        next.cause = cause.to_string();
        self.epochs.push(next);
        Ok(self.epochs.last().expect("pushed"))
    }

    /// Reads a recorded log: one epoch per line, the first at iteration 1, strictly
    /// increasing, each a valid graph among its members.
    pub fn from_jsonl(text: &str, file: &str) -> Result<Membership, MembershipError> {
        let mut epochs: Vec<Epoch> = Vec::new();
        for (k, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let at = format!("{file} line {}", k + 1);
            let e: Epoch = serde_json::from_str(line).map_err(|e| fail(&at, e.to_string()))?;
            match epochs.last() {
                None if e.first != 1 => {
                    return Err(fail(
                        at,
                        format!("the first epoch must begin at iteration 1, not {}", e.first),
                    ))
                }
                Some(p) if e.first <= p.first => {
                    return Err(fail(
                        at,
                        format!(
                            "epoch at iteration {} is not after the one at {}",
                            e.first, p.first
                        ),
                    ))
                }
                _ => {}
            }
            if e.members.windows(2).any(|w| w[0] >= w[1]) || e.members.is_empty() {
                return Err(fail(at, "members must be non-empty, sorted and distinct"));
            }
            if let Some((id, th)) = e
                .start_theta
                .iter()
                .find(|(id, th)| !e.is_member(**id) || !th.iter().all(|x| x.is_finite()))
            {
                return Err(fail(
                    at,
                    format!(
                        "start_theta of agent {id} ({} values): not a member, or not all finite",
                        th.len()
                    ),
                ));
            }
            for &(a, b) in &e.edges {
                if a >= b || !e.is_member(a) || !e.is_member(b) {
                    return Err(fail(
                        at,
                        format!("edge ({a}, {b}) must join two members, smaller id first"),
                    ));
                }
            }
            epochs.push(e);
        }
        if epochs.is_empty() {
            return Err(fail(file, "no epoch"));
        }
        Ok(Membership { epochs })
    }

    /// One epoch per line.
    pub fn to_jsonl(&self) -> String {
        self.epochs
            .iter()
            .map(|e| serde_json::to_string(e).expect("an epoch serialises") + "\n")
            .collect()
    }

    pub fn epochs(&self) -> &[Epoch] {
        &self.epochs
    }

    /// The epoch that iteration t runs under.
    pub fn at(&self, t: u64) -> &Epoch {
        let k = self.epochs.partition_point(|e| e.first <= t);
        &self.epochs[k.saturating_sub(1)]
    }

    /// The universe size U: one more than the largest id ever a member.
    pub fn universe(&self) -> usize {
        self.epochs
            .iter()
            .filter_map(|e| e.members.last())
            .max()
            .map_or(0, |&m| m + 1)
    }

    /// True when nothing ever changes (one epoch).
    pub fn is_fixed(&self) -> bool {
        self.epochs.len() == 1
    }
}

/// `change` without the ids in `gone`: their leaves, joins and edges dropped.
fn without(change: &Change, gone: &BTreeSet<usize>) -> Change {
    let keep = |&(a, b): &(usize, usize)| !gone.contains(&a) && !gone.contains(&b);
    Change {
        at: change.at,
        leave: change
            .leave
            .iter()
            .copied()
            .filter(|i| !gone.contains(i))
            .collect(),
        join: change
            .join
            .iter()
            .filter(|j| !gone.contains(&j.id))
            .map(|j| Join {
                id: j.id,
                edges: j.edges.iter().copied().filter(keep).collect(),
                theta: j.theta.clone(),
            })
            .collect(),
        edges: change
            .edges
            .as_ref()
            .map(|e| EdgeChange {
                add: e.add.iter().copied().filter(keep).collect(),
                remove: e.remove.iter().copied().filter(keep).collect(),
            })
            .filter(|e| !e.add.is_empty() || !e.remove.is_empty()),
    }
}
