//! Agent i's estimates theta-hat^i_j of the other agents' parameters, in one place behind
//! one interface that `AgentCore` calls at two points of an iteration:
//! - `mix` (eq. 10): with the neighbours' push-sum messages, theta-hat^i_t;
//! - `correct` (eq. 20): with the neighbours' true-parameter changes, breve-theta^i_{t+1}.
//!
//! Two variants (scenario field `estimates`):
//! - `push_sum` (the paper, the default): every agent tracks all N agents; w_il =
//!   1/(|N_l| + 1), the injection of eq. (20) is scaled by N.
//! - `local_push_sum` (beyond the paper, opt-in, docs/LOCAL_PUSH_SUM.md): theta_j is
//!   estimated only inside the ball B_j = N^R_j (R >= 2 kappa_p, default 2 kappa_p), with
//!   weights w^(j)_il = 1/(|N_l cap B_j| + 1), its own p^(j) and the injection scaled by
//!   |B_j|; so (1/|B_j|) sum_{i in B_j} breve-theta^i_j = theta_j after every iteration.
//!   Agent i holds the rows j in N^R_i only, and a mix message on edge l -> i holds the
//!   entries j with l, i in B_j.
//!
//! Where every ball is the whole graph (R >= diameter) the local variant does the global
//! one's arithmetic in the same order and ends bit-identical (tested).

use crate::model::graph::Graph;
use crate::model::params::{HeldRows, Params};
use crate::protocol::wire::{LocalMix, Mix, NeighbourBody, Rows};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::Arc;

/// The scenario field `estimates`: how agents estimate the others' parameters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum EstimatesSpec {
    /// The paper's push-sum over the whole graph (eq. 10, 20).
    #[default]
    PushSum,
    /// Push-sum of theta_j inside B_j = N^R_j only (R defaults to 2 kappa_p).
    LocalPushSum {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        radius: Option<u32>,
    },
}

impl EstimatesSpec {
    /// The radius R of the balls, or None for the global push-sum.
    pub fn radius(&self, kappa_p: u32) -> Option<u32> {
        match self {
            EstimatesSpec::PushSum => None,
            EstimatesSpec::LocalPushSum { radius } => Some(radius.unwrap_or(2 * kappa_p)),
        }
    }
}

/// The push-sum weights p of the durable state: one for the global push-sum, one per held
/// ball for the local one (in `ids` order).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Weights {
    One(f64),
    PerBall(Vec<f64>),
}

impl Weights {
    /// Becomes the durable form of p (one per ball when `local`, else the one number p[0]),
    /// reusing its buffer.
    fn assign(&mut self, local: bool, p: &[f64]) {
        match (local, &mut *self) {
            (true, Weights::PerBall(v)) => {
                v.clear();
                v.extend_from_slice(p);
            }
            (true, _) => *self = Weights::PerBall(p.to_vec()),
            (false, _) => *self = Weights::One(p[0]),
        }
    }
}

/// What an agent sent in the mixing stage of one iteration: its p and breve-theta^i then.
#[derive(Clone, Debug)]
pub struct SentMix {
    p: Arc<[f64]>,
    breve: Arc<[f64]>,
}

/// One received push-sum message, filed until all neighbours' are in.
#[derive(Clone, Debug)]
enum Filed {
    Global(Mix),
    Local(LocalMix),
}

/// Which rows agent i holds and the weights of its sums (built once from the graph).
struct Layout {
    /// N_i with i, sorted: the index set of the sums over l in eq. (10) and (20).
    closed: Vec<usize>,
    /// Position of i in `closed`.
    me: usize,
    /// Global: w_il in `closed` order.
    w: Vec<f64>,
    /// Local: per closed l, the held-row positions of the entries shared with l (all rows
    /// for l = i) and w^(j)_il for each.
    shared: Vec<Arc<[usize]>>,
    shared_w: Vec<Vec<f64>>,
    /// Local: per neighbour position k, the ids of the entries on the edge (either way).
    shared_ids: Vec<Arc<[usize]>>,
    /// eq. (20): per closed l whose row i holds, (its row position, w^(l)_il |B_l|).
    inject: Vec<Option<(usize, f64)>>,
}

/// Agent i's push-sum state (durable: breve-theta^i, p) and its estimates theta-hat^i.
pub struct ParamEstimates {
    id: usize,
    d: usize,
    local: bool,
    /// Local with balls = components (R = infinity: the paper's push-sum on a graph that is
    /// not connected): every ball i holds is i's component.
    components: bool,
    layout: Layout,
    /// breve-theta^i (held rows).
    breve: HeldRows,
    /// p_i (global: one value; local: p^(j)_i per held row).
    p: Vec<f64>,
    /// theta-hat^i of the current (or last) iteration.
    estimates: HeldRows,
    /// sum_l w_il breve-theta^l_t: shared by eq. (10) and eq. (20).
    mix_sum: Params,
    /// The neighbours' messages of this iteration, by neighbour position.
    inbox: Vec<Option<Filed>>,
    filed: usize,
}

impl ParamEstimates {
    /// A fresh agent: breve-theta^i = 0, p = 1 (Algorithm 1).
    pub fn new(graph: &Graph, spec: EstimatesSpec, kappa_p: u32, id: usize, d: usize) -> Self {
        let mut e = ParamEstimates::empty(graph, spec, kappa_p, id, d);
        e.p.fill(1.0);
        e
    }

    /// Beyond the paper (the scenario's `initial_theta`, known to every agent): breve-theta^i_j
    /// = theta-hat^i_j = theta_{j,1} for every held j, p = 1. Every ball's invariant holds
    /// ((1/|B_j|) sum_{i in B_j} breve-theta^i_j = theta_{j,1}, sum p = |B_j|), and the
    /// estimates are exact at the start, as they are with theta = 0. Ids without a row
    /// (joiners beyond the scenario's N) stay 0.
    pub fn start_from(&mut self, theta: &[Vec<f64>]) {
        for k in 0..self.breve.ids().len() {
            let j = self.breve.ids()[k];
            if let Some(row) = theta.get(j) {
                self.breve.table_mut().row_mut(k).copy_from_slice(row);
                self.estimates.table_mut().row_mut(k).copy_from_slice(row);
            }
        }
    }

    /// From a checkpoint's breve-theta^i (held rows, `ids` order) and p.
    pub fn restore(
        graph: &Graph,
        spec: EstimatesSpec,
        kappa_p: u32,
        id: usize,
        d: usize,
        breve: &Params,
        p: &Weights,
    ) -> Result<Self, String> {
        let mut e = ParamEstimates::empty(graph, spec, kappa_p, id, d);
        e.p = e.checked(breve, p, "core")?;
        e.breve
            .table_mut()
            .as_mut_slice()
            .copy_from_slice(breve.as_slice());
        Ok(e)
    }

    fn empty(graph: &Graph, spec: EstimatesSpec, kappa_p: u32, id: usize, d: usize) -> Self {
        let n = graph.n();
        let closed = graph.closed_neighbours(id);
        let me = closed.binary_search(&id).expect("closed holds i");
        let radius = ball_radius(graph, spec, kappa_p);
        let ids: Arc<[usize]> = estimated_ids(graph, spec, kappa_p, id).into();
        let mut layout = Layout {
            w: closed
                .iter()
                .map(|&l| graph.push_sum_weight(id, l))
                .collect(),
            closed,
            me,
            shared: Vec::new(),
            shared_w: Vec::new(),
            shared_ids: Vec::new(),
            inject: Vec::new(),
        };
        match radius {
            None => {
                layout.inject = layout
                    .closed
                    .iter()
                    .zip(&layout.w)
                    .map(|(&l, &w)| Some((l, w * n as f64)))
                    .collect();
            }
            Some(r) => local_layout(graph, id, r, &ids, &mut layout),
        }
        let rows = ids.len();
        ParamEstimates {
            id,
            d,
            local: radius.is_some(),
            components: radius == Some(u32::MAX),
            layout,
            estimates: HeldRows::zeros(ids.clone(), d),
            breve: HeldRows::zeros(ids, d),
            p: vec![0.0; if radius.is_some() { rows } else { 1 }],
            mix_sum: Params::zeros(rows, d),
            inbox: vec![None; graph.degree(id)],
            filed: 0,
        }
    }

    /// The agents whose parameters agent i estimates, ascending.
    pub fn ids(&self) -> &[usize] {
        self.breve.ids()
    }

    /// theta-hat^i of the current (or last) iteration.
    pub fn estimates(&self) -> &HeldRows {
        &self.estimates
    }

    /// breve-theta^i (held rows).
    pub fn breve(&self) -> &HeldRows {
        &self.breve
    }

    /// p_i for the estimate of theta_j (the same for every j with the global push-sum).
    pub fn weight(&self, j: usize) -> Option<f64> {
        if self.local {
            self.breve.position(j).map(|k| self.p[k])
        } else {
            (j < self.breve.ids().len()).then_some(self.p[0])
        }
    }

    /// The durable state: breve-theta^i (held rows) and p.
    pub fn durable(&self) -> (Params, Weights) {
        let mut durable = (Params::zeros(0, 0), Weights::One(0.0));
        self.durable_into(&mut durable);
        durable
    }

    /// `durable` written into `to`, reusing its buffers (an agent host checkpoints every agent
    /// each iteration).
    pub fn durable_into(&self, to: &mut (Params, Weights)) {
        to.0.assign(self.breve.table());
        to.1.assign(self.local, &self.p);
    }

    /// The weights of a durable (breve, p) pair, checked against the rows this agent holds;
    /// `field` prefixes the field names in errors (`core`, `core.sent`).
    fn checked(&self, breve: &Params, p: &Weights, field: &str) -> Result<Vec<f64>, String> {
        let (id, d, rows) = (self.id, self.d, self.breve.ids().len());
        if breve.n() != rows || breve.d() != d {
            return Err(format!(
                "field `{field}.breve`: {} x {} values, agent {id} holds {rows} x {d}",
                breve.n(),
                breve.d()
            ));
        }
        let p = match (p, self.local) {
            (Weights::One(p), false) => vec![*p],
            (Weights::PerBall(p), true) if p.len() == rows => p.clone(),
            // The paper's push-sum over a connected graph, restored where the same members
            // are one component of a larger universe (an id that joins later is isolated in
            // the epochs before it): every ball held is that one set, mixed with the same
            // weights, so each p^(j)_i is the one p_i (as `reseed` keeps it at a boundary).
            (Weights::One(p), true) if self.components => vec![*p; rows],
            _ => {
                return Err(format!(
                    "field `{field}.p`: expected {}",
                    if self.local {
                        format!("{rows} weights (one per ball held)")
                    } else {
                        "one number".into()
                    }
                ))
            }
        };
        if !p.iter().all(|p| p.is_finite() && *p > 0.0) {
            return Err(format!(
                "field `{field}.p`: weights must be positive and finite"
            ));
        }
        Ok(p)
    }

    /// The durable form of a `snapshot` (for the checkpoint of the iteration that sent it),
    /// written into `to` as `durable_into` does.
    pub fn durable_sent_into(&self, m: &SentMix, to: &mut (Params, Weights)) {
        to.0.assign_rows(self.breve.ids().len(), self.d, &m.breve);
        to.1.assign(self.local, &m.p);
    }

    /// A `snapshot` from its durable form, checked like the state (`field` names it).
    pub fn restore_sent(
        &self,
        breve: &Params,
        p: &Weights,
        field: &str,
    ) -> Result<SentMix, String> {
        let p = self.checked(breve, p, field)?;
        Ok(SentMix {
            p: p.into(),
            breve: Arc::from(breve.as_slice()),
        })
    }

    /// Bytes of push-sum state this agent keeps: breve-theta^i, theta-hat^i, the mix sum
    /// and the weights p (the vectors' payload; their headers are a few words more).
    pub fn state_bytes(&self) -> usize {
        let rows = self.breve.ids().len();
        (3 * rows * self.d + self.p.len() + rows) * 8
    }

    /// Values in a mix message to one neighbour (for reports: bytes per message).
    pub fn message_len(&self, k: usize) -> usize {
        if self.local {
            self.layout.shared_ids[k].len() * (self.d + 1)
        } else {
            self.breve.ids().len() * self.d + 1
        }
    }

    /// eq. (10), sending side: (p_{i,t}, breve-theta^i_t) as they are at the start of the
    /// iteration, copied once; the messages share it, and it is kept to answer `Resend`.
    pub fn snapshot(&self) -> SentMix {
        self.snapshot_into(None)
    }

    /// `snapshot`, written into the buffers of an old one when nothing else holds them (in
    /// process, the snapshot of two iterations ago: its messages are consumed by then), so
    /// that no |B| d-float allocation is made per iteration.
    pub fn snapshot_into(&self, old: Option<SentMix>) -> SentMix {
        fn reuse(old: Option<Arc<[f64]>>, now: &[f64]) -> Arc<[f64]> {
            match old {
                Some(mut a) if a.len() == now.len() => match Arc::get_mut(&mut a) {
                    Some(buf) => {
                        buf.copy_from_slice(now);
                        a
                    }
                    None => Arc::from(now),
                },
                _ => Arc::from(now),
            }
        }
        let (p, breve) = old.map_or((None, None), |m| (Some(m.p), Some(m.breve)));
        SentMix {
            p: reuse(p, &self.p),
            breve: reuse(breve, self.breve.as_slice()),
        }
    }

    /// The message of `sent` to the k-th neighbour (sorted order): the whole table (shared,
    /// not copied) for the global push-sum, the entries of the balls holding both for the
    /// local one.
    pub fn message(&self, sent: &SentMix, k: usize) -> NeighbourBody {
        if !self.local {
            return NeighbourBody::Mix(Mix {
                p: sent.p[0],
                breve: sent.breve.clone(),
            });
        }
        let rows = &self.layout.shared[k + (k >= self.layout.me) as usize];
        // The snapshot's rows are shared, not copied; the wire carries only them.
        NeighbourBody::LocalMix(Box::new(LocalMix {
            ids: self.layout.shared_ids[k].clone(),
            p: rows.iter().map(|&r| sent.p[r]).collect(),
            breve: Rows::picked(sent.breve.clone(), rows.clone(), self.d),
        }))
    }

    /// The message to the k-th neighbour now (`message` of a fresh `snapshot`).
    pub fn outgoing(&self, k: usize) -> NeighbourBody {
        self.message(&self.snapshot(), k)
    }

    /// True if this is a push-sum message (either variant).
    pub fn is_mix(body: &NeighbourBody) -> bool {
        matches!(body, NeighbourBody::Mix(_) | NeighbourBody::LocalMix(_))
    }

    /// Neighbour positions whose message of this iteration is still missing.
    pub fn missing(&self) -> Vec<usize> {
        (0..self.inbox.len())
            .filter(|&k| self.inbox[k].is_none())
            .collect()
    }

    /// True once every neighbour's message is filed.
    pub fn ready(&self) -> bool {
        self.filed == self.inbox.len()
    }

    pub fn already_filed(&self, k: usize) -> bool {
        self.inbox[k].is_some()
    }

    /// Validates the k-th neighbour's message (`from`) and files it.
    // `!(p.is_finite() && p > 0.0)` reads as the check it is, NaN included.
    #[allow(clippy::nonminimal_bool)]
    pub fn file(&mut self, k: usize, from: usize, body: NeighbourBody) -> Result<(), String> {
        let d = self.d;
        let filed = match (body, self.local) {
            (NeighbourBody::Mix(mix), false) => {
                let want = self.breve.ids().len() * d;
                if mix.breve.len() != want {
                    return Err(format!(
                        "mix from {from}: breve has {} values, expected N d = {want}",
                        mix.breve.len()
                    ));
                }
                if !(mix.p.is_finite() && mix.p > 0.0) || !all_finite(&mix.breve) {
                    return Err(format!(
                        "mix from {from}: p or breve not finite and positive"
                    ));
                }
                Filed::Global(mix)
            }
            (NeighbourBody::LocalMix(mix), true) => {
                let want = &self.layout.shared_ids[k];
                if mix.ids[..] != want[..] {
                    return Err(format!(
                        "local mix from {from}: entries {:?}, expected the balls holding both {from} and {}: {:?}",
                        mix.ids, self.id, want
                    ));
                }
                if mix.p.len() != want.len() || mix.breve.len() != want.len() * d {
                    return Err(format!(
                        "local mix from {from}: {} weights and {} values for {} entries of d = {d}",
                        mix.p.len(),
                        mix.breve.len(),
                        want.len()
                    ));
                }
                if !mix.p.iter().all(|p| p.is_finite() && *p > 0.0)
                    || !mix.breve.chunks().all(all_finite)
                {
                    return Err(format!(
                        "local mix from {from}: p or breve not finite and positive"
                    ));
                }
                Filed::Local(*mix)
            }
            (NeighbourBody::Mix(_), true) => {
                return Err(format!(
                    "mix from {from}: a global push-sum message, this run uses the local push-sum"
                ))
            }
            (NeighbourBody::LocalMix(_), false) => {
                return Err(format!(
                    "mix from {from}: a local push-sum message, this run uses the global push-sum"
                ))
            }
            (other, _) => unreachable!("not a mix: {}", other.kind()),
        };
        self.inbox[k] = Some(filed);
        self.filed += 1;
        Ok(())
    }

    /// eq. (10): p_{i,t+1} = sum_l w_il p_{l,t} and
    /// theta-hat^i_{j,t} = sum_l w_il breve-theta^l_{j,t} / p_{i,t+1}, once all are filed.
    pub fn mix(&mut self) {
        assert!(self.ready(), "mix before all messages are in");
        let sum = self.mix_sum.as_mut_slice();
        sum.fill(0.0);
        let me = self.layout.me;
        if !self.local {
            let mut p_next = 0.0;
            for (c, &w_il) in self.layout.w.iter().enumerate() {
                let (p_l, breve_l) = if c == me {
                    (self.p[0], self.breve.as_slice())
                } else {
                    match &self.inbox[c - (c > me) as usize] {
                        Some(Filed::Global(m)) => (m.p, &m.breve[..]),
                        _ => unreachable!("checked when filed"),
                    }
                };
                p_next += w_il * p_l;
                for (acc, b) in sum.iter_mut().zip(breve_l) {
                    *acc += w_il * b;
                }
            }
            for (e, s) in self
                .estimates
                .table_mut()
                .as_mut_slice()
                .iter_mut()
                .zip(sum.iter())
            {
                *e = s / p_next;
            }
            self.p[0] = p_next;
        } else {
            let d = self.d;
            let mut p_next = vec![0.0; self.p.len()];
            // i's own rows are all its rows, in order.
            let own = self.breve.as_slice();
            for c in 0..self.layout.closed.len() {
                let rows = &self.layout.shared[c];
                let ws = &self.layout.shared_w[c];
                let (p_l, breve_l): (&[f64], Option<&Rows>) = if c == me {
                    (&self.p, None)
                } else {
                    match &self.inbox[c - (c > me) as usize] {
                        Some(Filed::Local(m)) => (&m.p, Some(&m.breve)),
                        _ => unreachable!("checked when filed"),
                    }
                };
                for (m, (&r, &w)) in rows.iter().zip(ws).enumerate() {
                    p_next[r] += w * p_l[m];
                    let acc = &mut sum[r * d..(r + 1) * d];
                    let row = match breve_l {
                        Some(b) => b.row(m, d),
                        None => &own[m * d..(m + 1) * d],
                    };
                    for (a, b) in acc.iter_mut().zip(row) {
                        *a += w * b;
                    }
                }
            }
            let est = self.estimates.table_mut().as_mut_slice();
            for (r, p) in p_next.iter().enumerate() {
                for x in r * d..(r + 1) * d {
                    est[x] = sum[x] / p;
                }
            }
            self.p = p_next;
        }
        self.inbox.iter_mut().for_each(|m| *m = None);
        self.filed = 0;
    }

    /// eq. (20): breve-theta^i_{j,t+1} = sum_l w_il breve-theta^l_{j,t}
    /// plus [j in N_i + i] w_ij n_j (theta_{j,t+1} - theta_{j,t}), n_j = N (global) or |B_j|.
    /// `delta(c)` is the change of the c-th agent of N_i + i (sorted), i's own included.
    pub fn correct<'a>(&mut self, delta: impl Fn(usize) -> &'a [f64]) {
        // breve-theta^i_{t+1} is built in the mix-sum buffer; the old breve becomes the next
        // iteration's buffer.
        std::mem::swap(self.breve.table_mut(), &mut self.mix_sum);
        let breve = self.breve.table_mut();
        for (c, inj) in self.layout.inject.iter().enumerate() {
            if let Some((row, factor)) = *inj {
                for (b, dj) in breve.row_mut(row).iter_mut().zip(delta(c)) {
                    *b += factor * dj;
                }
            }
        }
    }
}

/// The agents whose parameters agent i estimates, ascending (all N, or N^R_i; under
/// membership changes with the paper's push-sum, i's component).
pub fn estimated_ids(graph: &Graph, spec: EstimatesSpec, kappa_p: u32, i: usize) -> Vec<usize> {
    match ball_radius(graph, spec, kappa_p) {
        None => (0..graph.n()).collect(),
        Some(r) => graph.k_hop(i, r),
    }
}

/// The radius of the balls B_j = N^R_j: None for the paper's push-sum over a connected
/// graph (one ball, everyone); where the graph of an epoch is not connected (ids that are not
/// members are isolated, or a departure split it), the paper's push-sum runs in each
/// component, which is the localized arithmetic with balls = components (R = infinity).
pub fn ball_radius(graph: &Graph, spec: EstimatesSpec, kappa_p: u32) -> Option<u32> {
    spec.radius(kappa_p)
        .or_else(|| (!graph.is_connected()).then_some(u32::MAX))
}

/// B_j: the agents that estimate theta_j (all, N^R_j, or j's component).
pub fn ball(graph: &Graph, spec: EstimatesSpec, kappa_p: u32, j: usize) -> Vec<usize> {
    match ball_radius(graph, spec, kappa_p) {
        None => (0..graph.n()).collect(),
        Some(r) => graph.k_hop(j, r),
    }
}

/// What `ParamEstimates::reseed` did to an agent's rows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Reseeded {
    /// Rows carried over (their ball is the same set of agents as before).
    pub kept: usize,
    /// Rows restarted (a new ball, or one whose members changed).
    pub restarted: usize,
}

impl ParamEstimates {
    /// A joining agent's state: every row restarts (its balls are new to it).
    pub fn joining(
        graph: &Graph,
        spec: EstimatesSpec,
        kappa_p: u32,
        id: usize,
        theta_own: &[f64],
    ) -> (ParamEstimates, Reseeded) {
        let mut e = ParamEstimates::empty(graph, spec, kappa_p, id, theta_own.len());
        e.p.fill(1.0);
        e.seed_own_row(graph, spec, kappa_p, theta_own);
        let done = Reseeded {
            kept: 0,
            restarted: e.breve.ids().len(),
        };
        (e, done)
    }

    /// A restarted ball B_i at i itself: breve-theta^i_i = |B_i| theta_i (theta-hat^i_i =
    /// theta_i); the other members' rows of B_i restart at 0 (as `empty` made them).
    fn seed_own_row(
        &mut self,
        graph: &Graph,
        spec: EstimatesSpec,
        kappa_p: u32,
        theta_own: &[f64],
    ) {
        if let Some(r) = self.breve.position(self.id) {
            let m = ball(graph, spec, kappa_p, self.id).len() as f64;
            for (b, x) in self.breve.table_mut().row_mut(r).iter_mut().zip(theta_own) {
                *b = m * x;
            }
            self.estimates
                .table_mut()
                .row_mut(r)
                .copy_from_slice(theta_own);
        }
    }

    /// Agent i's push-sum state across a membership change, from `old` (under the graph
    /// before) to the layout of `graph` (after). The invariant of every ball,
    /// sum_{i in B_j} breve-theta^i_j = |B_j| theta_j and sum_{i in B_j} p^(j)_i = |B_j|,
    /// holds again by construction:
    /// - a ball whose set of members is unchanged keeps every member's row and weight (the
    ///   sums are over the same agents; the new weights are column-stochastic again, so the
    ///   mixing after the change keeps them);
    /// - any other ball (new, or with agents gone or come: a departed agent's mass is lost)
    ///   restarts from the paper's initial condition shifted to theta_j: breve-theta^j_j =
    ///   |B_j| theta_j at j itself, breve-theta^i_j = 0 elsewhere, p^(j) = 1 everywhere.
    ///   Every member decides this alone, from the two graphs, and reaches the same verdict.
    pub fn reseed(
        old: &ParamEstimates,
        (old_graph, graph): (&Graph, &Graph),
        spec: EstimatesSpec,
        kappa_p: u32,
        theta_own: &[f64],
    ) -> (ParamEstimates, Reseeded) {
        let (id, d) = (old.id, old.d);
        let mut e = ParamEstimates::empty(graph, spec, kappa_p, id, d);
        let ids: Vec<usize> = e.breve.ids().to_vec();
        let mut done = Reseeded::default();
        let mut p = vec![1.0; ids.len()];
        let mut own_restarted = false;
        for (r, &j) in ids.iter().enumerate() {
            let kept = old.breve.position(j).filter(|_| {
                j < old_graph.n()
                    && ball(old_graph, spec, kappa_p, j) == ball(graph, spec, kappa_p, j)
            });
            match kept {
                Some(k) => {
                    p[r] = old.weight(j).expect("a held row has a weight");
                    done.kept += 1;
                    e.breve
                        .table_mut()
                        .row_mut(r)
                        .copy_from_slice(old.breve.table().row(k));
                    e.estimates
                        .table_mut()
                        .row_mut(r)
                        .copy_from_slice(old.estimates.table().row(k));
                }
                // A restarted row stays as `empty` made it (0), but i's own.
                None => {
                    done.restarted += 1;
                    own_restarted |= j == id;
                }
            }
        }
        if own_restarted {
            e.seed_own_row(graph, spec, kappa_p, theta_own);
        }
        if e.local {
            e.p = p;
        } else {
            // One ball (everyone): either all rows were kept, with the one weight of before,
            // or the ball changed and every row restarted with p = 1.
            debug_assert!(
                p.iter().all(|&x| x == p[0]),
                "one ball: all kept or all restarted"
            );
            e.p = vec![p[0]];
        }
        (e, done)
    }
}

/// The local layout of agent i: per closed l the rows shared with l and w^(j)_il, and the
/// injection factors w^(l)_il |B_l|.
fn local_layout(graph: &Graph, id: usize, radius: u32, ids: &[usize], layout: &mut Layout) {
    // B_j for every held j (each a truncated BFS: the cost is the ball's, not N's).
    let balls: HashMap<usize, Vec<usize>> =
        ids.iter().map(|&j| (j, graph.k_hop(j, radius))).collect();
    let in_ball = |j: usize, x: usize| balls[&j].binary_search(&x).is_ok();
    // w^(j)_il = 1/(|N_l cap B_j| + 1), for l in B_j and i in N_l + l.
    let weight = |j: usize, l: usize| {
        let inside = graph
            .neighbours(l)
            .iter()
            .filter(|&&m| in_ball(j, m))
            .count();
        1.0 / (inside as f64 + 1.0)
    };
    for &l in &layout.closed {
        let (rows, ws): (Vec<usize>, Vec<f64>) = ids
            .iter()
            .enumerate()
            .filter(|&(_, &j)| in_ball(j, l))
            .map(|(r, &j)| (r, weight(j, l)))
            .unzip();
        if l != id {
            layout
                .shared_ids
                .push(rows.iter().map(|&r| ids[r]).collect::<Vec<_>>().into());
        }
        layout.shared.push(rows.into());
        layout.shared_w.push(ws);
    }
    layout.inject = layout
        .closed
        .iter()
        .map(|&l| {
            let row = ids.binary_search(&l).ok()?;
            // i in B_l (it holds row l), and i is in N_l + l.
            Some((row, weight(l, l) * balls[&l].len() as f64))
        })
        .collect();
}

/// True if no value is NaN or infinite: exactly those have every exponent bit set. A count
/// of integer compares, which the compiler vectorises (a float fold, as before, is one long
/// dependency chain: it was 5% of a run).
pub fn all_finite(xs: &[f64]) -> bool {
    const EXP: u64 = 0x7ff0_0000_0000_0000;
    xs.iter().filter(|x| (x.to_bits() & EXP) == EXP).count() == 0
}
