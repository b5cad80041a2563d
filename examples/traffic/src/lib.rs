//! Traffic signals on a road network: an environment that lives outside dscp's crates, run
//! by dscp's own agent and env-server programs (`agent::main_with`, `env_server::main_with`)
//! and by its in-process runner (`common::run::sim::InProcess`), through one factory.
//!
//! Intersection i holds q_i in 0..=4 cars queued on its main road. Its action is the phase:
//! 0 = green for the main road (a car leaves with probability `service`), 1 = green for the
//! cross street. A car arrives with probability `arrival[i]`. Its reward reads its 1-hop
//! neighbourhood (so `RewardForm::General`, not a sum of pairwise terms):
//!   r_i = -q_i / 4                              (waiting cars)
//!         - cross_cost * [a_i = 0]              (the cross street waits on main green)
//!         + green_wave * (share of neighbours on i's phase)
//!         - gridlock * [q_i = 4 and some neighbour's q_j = 4]   (spillback blocks the junction)

use common::model::env::{FactoredEnv, LocalPair, RewardForm};
use common::model::graph::Graph;
use common::protocol::scenario::CustomEnvSpec;
use serde::Deserialize;

const LEVELS: usize = 5;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Params {
    /// Arrival probability per intersection (one per agent).
    arrival: Vec<f64>,
    service: f64,
    cross_cost: f64,
    green_wave: f64,
    gridlock: f64,
}

pub struct Traffic {
    p: Params,
    scope: Vec<Vec<usize>>,
    start: [(usize, f64); 1],
    /// transitions[i][q * 2 + a].
    transitions: Vec<Vec<Vec<(usize, f64)>>>,
}

/// The factory dscp's programs call for `{"kind": "custom", "name": "traffic", ...}`.
pub fn factory(
    spec: &CustomEnvSpec,
    graph: &Graph,
    kappa_r: u32,
) -> Result<Box<dyn FactoredEnv>, String> {
    if spec.name != "traffic" {
        return Err(format!(
            "this program knows the custom environment `traffic`, not `{}`",
            spec.name
        ));
    }
    let p: Params =
        serde_json::from_value(spec.params.clone()).map_err(|e| format!("params: {e}"))?;
    if p.arrival.len() != graph.n() {
        return Err(format!(
            "params.arrival: {} entries for {} intersections",
            p.arrival.len(),
            graph.n()
        ));
    }
    for (name, x) in p
        .arrival
        .iter()
        .map(|&x| ("params.arrival", x))
        .chain([("params.service", p.service)])
    {
        if !(0.0..=1.0).contains(&x) {
            return Err(format!("{name}: {x} is not a probability"));
        }
    }
    let transitions = p
        .arrival
        .iter()
        .map(|&lam| {
            (0..LEVELS * 2)
                .map(|k| {
                    let (q, a) = (k / 2, k % 2);
                    let leave = if a == 0 && q > 0 { p.service } else { 0.0 };
                    let mut next = [0.0; LEVELS];
                    // (arrival?, departure?) are independent.
                    for (arrive, pa) in [(1, lam), (0, 1.0 - lam)] {
                        for (depart, pd) in [(1, leave), (0, 1.0 - leave)] {
                            let q2 = (q + arrive).saturating_sub(depart).min(LEVELS - 1);
                            next[q2] += pa * pd;
                        }
                    }
                    next.iter()
                        .enumerate()
                        .filter(|(_, &x)| x > 0.0)
                        .map(|(q2, &x)| (q2, x))
                        .collect()
                })
                .collect()
        })
        .collect();
    Ok(Box::new(Traffic {
        scope: (0..graph.n()).map(|i| graph.k_hop(i, kappa_r)).collect(),
        p,
        start: [(0, 1.0)],
        transitions,
    }))
}

impl FactoredEnv for Traffic {
    fn name(&self) -> &'static str {
        "traffic"
    }
    fn n_agents(&self) -> usize {
        self.scope.len()
    }
    fn n_states(&self) -> usize {
        LEVELS
    }
    fn n_actions(&self) -> usize {
        2
    }
    fn initial(&self, _i: usize) -> &[(usize, f64)] {
        &self.start
    }
    fn transition(&self, i: usize, s: usize, a: usize) -> &[(usize, f64)] {
        &self.transitions[i][s * 2 + a]
    }
    fn reward_scope(&self, i: usize) -> &[usize] {
        &self.scope[i]
    }
    fn reward_form(&self) -> RewardForm {
        RewardForm::General
    }
    fn reward(&self, i: usize, local: &[LocalPair]) -> f64 {
        let me = self.scope[i]
            .iter()
            .position(|&j| j == i)
            .expect("i in its scope");
        let (q, a) = local[me];
        let others: Vec<LocalPair> = local
            .iter()
            .enumerate()
            .filter(|&(k, _)| k != me)
            .map(|(_, &z)| z)
            .collect();
        let same = others.iter().filter(|z| z.1 == a).count() as f64 / others.len().max(1) as f64;
        let full = LEVELS - 1;
        let spill = q == full && others.iter().any(|z| z.0 == full);
        -(q as f64) / full as f64 - if a == 0 { self.p.cross_cost } else { 0.0 }
            + self.p.green_wave * same
            - if spill { self.p.gridlock } else { 0.0 }
    }
    fn reward_bound(&self) -> f64 {
        1.0 + self.p.cross_cost.abs() + self.p.green_wave.abs() + self.p.gridlock.abs()
    }
}
