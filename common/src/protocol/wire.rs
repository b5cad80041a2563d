//! Wire types: every message between the environment and the agents, and between graph
//! neighbours. The in-process runner moves these same values; the networked processes carry
//! them as JSON (serde_json with `float_roundtrip`, so every f64 survives bit-exactly).

use serde::{Deserialize, Serialize};
use std::sync::Arc;

mod batch_wire;

// Vectors are `Arc<[f64]>`: one agent sends the same vector to each neighbour, and in
// process the copies are shared. On the wire they are plain JSON arrays.

/// Version of the payload schema; a receiver rejects any other.
pub const SCHEMA_VERSION: u32 = 1;

/// env -> agent i: the state s_{i,step} and the reward r_{i,step-1} of the previous step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Observation {
    pub iteration: u64,
    pub step: u64,
    /// s_{i,step}; after the last step (done) the final state, which nobody acts on.
    pub state: usize,
    /// r_{i,step-1}; None at step 0.
    pub reward: Option<f64>,
    /// The horizons T1 ~ Geom(1-gamma), T2 ~ Geom(1-gamma^{1/2}) of this iteration.
    pub t1: u64,
    pub t2: u64,
    /// True after step T1 + T2: the rollout is over and `reward` is r_{i,T1+T2}.
    pub done: bool,
    /// phi_i(s_{i,step}) in R^F, from a served model that answers feature vectors (`state`
    /// is then 0); empty otherwise.
    #[serde(
        default,
        skip_serializing_if = "<[_]>::is_empty",
        with = "crate::model::f64_bytes"
    )]
    pub features: Arc<[f64]>,
}

/// agent i -> env: a_{i,step}.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Action {
    pub iteration: u64,
    pub step: u64,
    pub action: usize,
}

/// env -> an agent host (`env/obs/host/<h>`): the observations of one burst for the agents
/// that host runs, one message instead of one per agent (the host checks that every id is
/// one of its own). On the wire in columns (`batch_wire`).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(try_from = "batch_wire::ObsColumns")]
pub struct ObsBatch {
    /// (agent id, its observation), in the order the env core produced them.
    pub obs: Vec<(usize, Observation)>,
}

/// An agent host -> env (`env/act/host/<h>`): the actions of its agents of one burst (the env
/// checks that every id is one the host declared in its liveliness token). On the wire in
/// columns (`batch_wire`).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(try_from = "batch_wire::ActColumns")]
pub struct ActBatch {
    pub acts: Vec<HostedAction>,
}

/// One agent's action in an `ActBatch`, with the generation that agent is at (its
/// membership decisions known, `Envelope::gen` of a single message).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostedAction {
    pub id: usize,
    #[serde(default, skip_serializing_if = "is_zero")]
    pub gen: u32,
    pub act: Action,
}

/// Push-sum round (eq. 10): the sender l's p_{l,t} and breve-theta^l_t (N x d, row-major).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mix {
    pub p: f64,
    pub breve: Arc<[f64]>,
}

/// Localized push-sum round (beyond the paper, `estimates.kind = local_push_sum`): for each
/// entry j of `ids`, one ball B_j that holds both sender l and receiver i, the sender's
/// p^(j)_{l,t} and breve-theta^l_{j,t}. `ids` ascending; `breve` is |ids| x d, row-major.
/// Carried on the same key as `Mix` (`edge/<from>/<to>/mix`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LocalMix {
    pub ids: Arc<[usize]>,
    pub p: Arc<[f64]>,
    pub breve: Rows,
}

/// Rows of a row-major table: on the wire (and in `values`) the selected rows one after
/// another, a plain array of floats. A sender shares its table and the row list instead of
/// copying the rows (in process nothing is copied); what is decoded from the wire holds
/// exactly the rows it carries.
#[derive(Clone)]
pub struct Rows {
    table: Arc<[f64]>,
    /// The rows of `table` meant, in order, and their width; None: all of `table`.
    pick: Option<(Arc<[usize]>, usize)>,
}

impl Rows {
    /// All of `values`, whatever the width.
    pub fn all(values: Arc<[f64]>) -> Rows {
        Rows {
            table: values,
            pick: None,
        }
    }

    /// Rows `rows` of `table`, each `d` values long.
    pub fn picked(table: Arc<[f64]>, rows: Arc<[usize]>, d: usize) -> Rows {
        debug_assert!(rows.iter().all(|&r| (r + 1) * d <= table.len()));
        Rows {
            table,
            pick: Some((rows, d)),
        }
    }

    /// The number of values.
    pub fn len(&self) -> usize {
        match &self.pick {
            None => self.table.len(),
            Some((rows, d)) => rows.len() * d,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Row m when rows are d values long (`len` a multiple of d is checked by the receiver).
    pub fn row(&self, m: usize, d: usize) -> &[f64] {
        let r = match &self.pick {
            None => m,
            Some((rows, width)) => {
                debug_assert_eq!(*width, d);
                rows[m]
            }
        };
        &self.table[r * d..(r + 1) * d]
    }

    /// The rows one after another, as slices.
    pub fn chunks(&self) -> impl Iterator<Item = &[f64]> {
        let (all, picked) = match &self.pick {
            None => (Some(&self.table[..]), None),
            Some((rows, d)) => (None, Some((rows, *d))),
        };
        all.into_iter().chain(
            picked.into_iter().flat_map(move |(rows, d)| {
                rows.iter().map(move |&r| &self.table[r * d..(r + 1) * d])
            }),
        )
    }

    /// The values, in wire order.
    pub fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.chunks().flat_map(|c| c.iter().copied())
    }
}

impl PartialEq for Rows {
    fn eq(&self, other: &Rows) -> bool {
        self.len() == other.len() && self.values().eq(other.values())
    }
}

impl std::fmt::Debug for Rows {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.values()).finish()
    }
}

impl Serialize for Rows {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.values())
    }
}

impl<'de> Deserialize<'de> for Rows {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Rows, D::Error> {
        Ok(Rows::all(Arc::<[f64]>::deserialize(d)?))
    }
}

/// What one agent reports about one origin agent, relayed hop by hop along edges.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Report {
    pub origin: usize,
    /// (s_{origin,T1}, a_{origin,T1}); present only within kappa_p hops of the origin.
    pub snapshot: Option<(usize, usize)>,
    /// r_{origin,T1..=T1+T2}; relayed within kappa_p + kappa_r hops. With the every-step
    /// estimator (beyond the paper) r_{origin,0..=T1+T2}.
    #[serde(with = "crate::model::f64_bytes")]
    pub rewards: Arc<[f64]>,
    /// Every-step estimator only (beyond the paper): (s_{origin,tau}, a_{origin,tau}) for
    /// tau = 0..T1, beside `snapshot` (so present within kappa_p hops); absent otherwise.
    #[serde(default, skip_serializing_if = "<[_]>::is_empty")]
    pub earlier: Arc<[(usize, usize)]>,
    /// With a model that answers feature vectors: the origin's vectors phi(s) of the states
    /// in `earlier` and `snapshot`, F numbers each, in that order; those states are then the
    /// indices of their vectors here (0, 1, ...). Empty otherwise.
    #[serde(
        default,
        skip_serializing_if = "<[_]>::is_empty",
        with = "crate::model::f64_bytes"
    )]
    pub features: Arc<[f64]>,
    /// With a critic (`learn::critic`, beyond the paper): c_{origin,t} = q_origin(s_t, a_t)
    /// for t = 0..=T1+T2, beside the rewards (so relayed as far); empty otherwise.
    #[serde(
        default,
        skip_serializing_if = "<[_]>::is_empty",
        with = "crate::model::f64_bytes"
    )]
    pub values: Arc<[f64]>,
}

/// One relay round: the reports of origins the sender learnt in the previous round.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Relay {
    pub round: u32,
    /// Shared by the copies to each neighbour (a JSON array on the wire).
    pub reports: Arc<[Report]>,
}

/// The true-parameter change theta_{l,t+1} - theta_{l,t} of the sender (eq. 20).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Delta {
    pub delta: Arc<[f64]>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NeighbourBody {
    Mix(Mix),
    /// Boxed: every message in the in-process queue is as large as the largest body, and
    /// this one is twice the others.
    LocalMix(Box<LocalMix>),
    Relay(Relay),
    Delta(Delta),
}

/// A message on the directed edge from -> to, for one iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeighbourMsg {
    pub iteration: u64,
    pub from: usize,
    pub to: usize,
    pub body: NeighbourBody,
}

impl NeighbourBody {
    /// The key suffix of this message kind (`edge/<from>/<to>/<kind>`).
    pub fn kind(&self) -> &'static str {
        match self {
            NeighbourBody::Mix(_) | NeighbourBody::LocalMix(_) => "mix",
            NeighbourBody::Relay(_) => "relay",
            NeighbourBody::Delta(_) => "delta",
        }
    }
}

/// A request to resend (loss recovery and restarts): "send me again what you sent me of
/// iteration `since` and later". Published by agent i on `resend/<i>` (heard by its
/// neighbours and the env) and by the env on `resend/env` (heard by every agent). Answers are
/// ordinary messages; receivers drop the copies they already have.
///
/// With `want`, only the one message named there is asked for (loss recovery: the receiver
/// knows exactly what it waits for); without, everything held of `since` and later (a
/// restart, or the last resort).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resend {
    pub since: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub want: Option<Want>,
}

/// The message a waiting process misses: of iteration `iteration`, the kind `what`, from each
/// sender in `from` (agent ids, ascending; empty when the env is the sender).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Want {
    pub iteration: u64,
    pub what: Wanted,
    pub from: Vec<usize>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Wanted {
    /// An agent waits for its neighbours' push-sum messages (eq. 10).
    Mix,
    /// ... for relay round `round`.
    Relay { round: u32 },
    /// ... for their changes (eq. 20).
    Delta,
    /// ... for the env's observation of `step`.
    Observation { step: u64 },
    /// The env waits for the agents' actions of `step`.
    Action { step: u64 },
}

/// What a resend request asks for, as the logs of both sides name it.
impl std::fmt::Display for Resend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.want {
            Some(w) => write!(f, "{w}"),
            None => write!(f, "everything of iteration {} and later", self.since),
        }
    }
}

/// What a waiting process misses, as its logs and abort messages say it.
impl std::fmt::Display for Want {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (t, from) = (self.iteration, &self.from);
        match self.what {
            Wanted::Mix => write!(f, "iteration {t}: mix from agents {from:?}"),
            Wanted::Relay { round } => {
                write!(f, "iteration {t}: relay round {round} from agents {from:?}")
            }
            Wanted::Delta => write!(f, "iteration {t}: delta from agents {from:?}"),
            Wanted::Observation { step } => {
                write!(
                    f,
                    "iteration {t}: the environment's observation of step {step}"
                )
            }
            Wanted::Action { step } => {
                write!(f, "iteration {t} step {step}: actions of agents {from:?}")
            }
        }
    }
}

/// One end of a message: the environment or agent i.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Peer {
    Env,
    Agent(usize),
}

/// env -> all agents: the run starts (after the join barrier), stops, or is aborted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Control {
    pub kind: ControlKind,
    pub scenario_hash: String,
    /// The first iteration to run (1 for a fresh run).
    pub start: u64,
    /// The last iteration (the scenario's T).
    pub iterations: u64,
    /// Publish a `Monitor` report every this many iterations (0: never).
    pub monitor_every: u64,
    /// Why, for `abort`.
    pub reason: Option<String>,
    /// `go`: the env-server may decide membership changes during the run (`--evict-after`),
    /// so every agent keeps the checkpoint before its last (an iteration may be redone).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub decisions_possible: bool,
    /// `members`: every decision of the run so far, in order (a late agent learns them all
    /// from one message).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub decisions: Vec<crate::protocol::membership::Decision>,
    /// `members`: agents that left on request and are no longer needed by anyone (every
    /// other member has completed their last iteration): they may exit.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub released: Vec<usize>,
    /// `members`: requests to join that the env-server refused, id -> why (the agent exits
    /// with the reason).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub refused: std::collections::BTreeMap<usize, String>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlKind {
    Go,
    Stop,
    Abort,
    /// The membership decisions of the run (on `ctl/members`).
    Members,
}

/// agent i -> env: the agent finished its last iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Status {
    pub iteration: u64,
    /// The final theta_i.
    pub theta: Vec<f64>,
    /// Inputs the agent rejected as invalid (bad input) during the run.
    pub dropped: u64,
    /// Copies and stale inputs it ignored (duplicates and retransmissions: harmless).
    #[serde(default)]
    pub duplicates: u64,
    /// The agent process's peak resident memory (VmHWM), MiB, where known.
    pub peak_rss_mib: Option<f64>,
    /// Not a final status but a request to leave the run (SIGTERM, `--leave-at`): the
    /// env-server removes the agent at its next boundary, after which the agent sends its
    /// final status.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub leaving: bool,
    /// Not a final status but a request to join the run as a new member (`agent --join`),
    /// with edges to these members: the env-server admits it at its next boundary (a
    /// decision on `ctl/members`) or refuses it (`Control::refused`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub join: Option<Vec<usize>>,
    /// Not a final status but a request of a member to change its edges (`agent --move-at`,
    /// a robot that moved): its neighbours from the env-server's next boundary on are these
    /// members (a decision with `edges` on `ctl/members`, or a refusal in the env-server's
    /// log; the agent goes on either way).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub moving: Option<Vec<usize>>,
}

/// agent i -> monitor, opt-in telemetry (it reveals parameters): after iteration t.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Monitor {
    pub iteration: u64,
    /// theta_{i,t}, the parameters at the start of iteration t.
    pub theta_before: Vec<f64>,
    /// theta_{i,t+1}.
    pub theta_after: Vec<f64>,
    /// theta-hat^i_t, row-major: the estimates agent i acted on in iteration t, one row per
    /// agent it estimates in ascending id order (all N with the paper's push-sum, the ball
    /// N^R_i with the localized one).
    pub estimates: Vec<f64>,
}

/// Every payload on the network: the schema version, the run and the sender, around the
/// message, so that a plain Zenoh subscriber shows readable, self-describing JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Envelope<T> {
    pub v: u32,
    pub run: String,
    /// `env`, `agent/<i>` or `host/<h>` (an agent host's batches).
    pub from: String,
    /// True when this copy answers a resend request (so a receiver's retransmission timer
    /// can tell a late original from a recovered copy, as TCP's timestamps do).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub resent: bool,
    /// The sender's generation: how many membership decisions of the run it knew
    /// (`membership::is_current`); 0, and absent, in a run without any.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub gen: u32,
    pub msg: T,
}

fn is_zero(g: &u32) -> bool {
    *g == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Shared rows go on the wire exactly as the copied rows did, and decode to equal rows.
    #[test]
    fn picked_rows_serialise_as_the_flat_array_of_those_rows() {
        let d = 3;
        let table: Arc<[f64]> = (0..12).map(|x| x as f64 * 0.5 - 1.0).collect();
        let rows: Arc<[usize]> = vec![3, 0, 2].into();
        let picked = Rows::picked(table.clone(), rows.clone(), d);
        let copied: Vec<f64> = rows
            .iter()
            .flat_map(|&r| table[r * d..(r + 1) * d].to_vec())
            .collect();
        let json = serde_json::to_string(&picked).unwrap();
        assert_eq!(json, serde_json::to_string(&copied).unwrap());
        let back: Rows = serde_json::from_str(&json).unwrap();
        assert_eq!(back, picked);
        assert_eq!(back.len(), 9);
        for m in 0..3 {
            assert_eq!(back.row(m, d), picked.row(m, d));
            assert_eq!(picked.row(m, d), &table[rows[m] * d..(rows[m] + 1) * d]);
        }
    }
}
