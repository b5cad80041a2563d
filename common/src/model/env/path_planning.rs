//! Robot-swarm path planning (paper Section VI-A, scenarios.md section 1).
//!
//! Actions: 0 = stay, 1 = first ("upper") out-edge, 2 = second ("lower") out-edge; an action
//! above the location's out-degree stays (rules i-iii). Transitions are deterministic.
//! Reward of agent i (movement P_i = (s_i -> P_i(s_i, a_i))):
//! - s_i = destination and `arrival_is_free`: 0 (the destination is absorbing and free);
//! - i stays: -r_eps;
//! - i moves: -r_eps - w_c |{ j in N^kr_i, j != i : P_j = P_i }| / N (same edge, same step).

use super::{pairwise_reward, FactoredEnv, LocalPair, RewardForm};
use crate::model::features::FeatureMap;
use crate::model::graph::Graph;

/// Number of local actions: stay, first out-edge, second out-edge.
pub const N_ACTIONS: usize = 3;

/// The location map: a directed graph of locations, out-degree at most 2.
#[derive(Clone, Debug, PartialEq)]
pub struct LocationMap {
    pub names: Vec<String>,
    /// out[s] = out-edges of location s in order (first = action 1).
    pub out: Vec<Vec<usize>>,
    pub destination: usize,
}

impl LocationMap {
    /// P_i(s, a): the next location (rules i-iii).
    pub fn next(&self, s: usize, a: usize) -> usize {
        if a == 0 || a > self.out[s].len() {
            s
        } else {
            self.out[s][a - 1]
        }
    }

    /// The 13-location map of the paper (scenarios.md section 1).
    pub fn paper() -> LocationMap {
        let names = [
            "b1", "b2", "b3", "b4", "b5", "c1", "c2", "c3", "c4", "d1", "d2", "d3", "e",
        ];
        let out: Vec<Vec<usize>> = vec![
            vec![5],
            vec![5, 6],
            vec![6, 7],
            vec![7, 8],
            vec![8],
            vec![9],
            vec![9, 10],
            vec![10, 11],
            vec![11],
            vec![12],
            vec![12],
            vec![12],
            vec![],
        ];
        LocationMap {
            names: names.iter().map(|s| s.to_string()).collect(),
            out,
            destination: 12,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct PathPlanningParams {
    pub map: LocationMap,
    /// Start location of every agent (rho is deterministic).
    pub starts: Vec<usize>,
    pub r_eps: f64,
    pub w_c: f64,
    pub arrival_is_free: bool,
    /// The N of the collision charge w_c / N: the scenario's number of agents, not the
    /// universe of ids under membership changes (an id that never joins, or joins later,
    /// changes nobody's reward).
    pub collision_n: usize,
}

pub struct PathPlanning {
    p: PathPlanningParams,
    n: usize,
    scope: Vec<Vec<usize>>,
    initial: Vec<[(usize, f64); 1]>,
    /// transitions[s * A + a] = [(P(s, a), 1.0)].
    transitions: Vec<[(usize, f64); 1]>,
}

impl PathPlanning {
    /// `graph` gives the reward scopes N^{kappa_r}_i.
    pub fn new(p: PathPlanningParams, graph: &Graph, kappa_r: u32) -> PathPlanning {
        let n = graph.n();
        assert_eq!(p.starts.len(), n, "one start per agent");
        let scope = (0..n).map(|i| graph.k_hop(i, kappa_r)).collect();
        let initial = p.starts.iter().map(|&s| [(s, 1.0)]).collect();
        let n_states = p.map.out.len();
        let transitions = (0..n_states * N_ACTIONS)
            .map(|k| [(p.map.next(k / N_ACTIONS, k % N_ACTIONS), 1.0)])
            .collect();
        PathPlanning {
            p,
            n,
            scope,
            initial,
            transitions,
        }
    }

    pub fn params(&self) -> &PathPlanningParams {
        &self.p
    }

    fn moves(&self, (s, a): LocalPair) -> bool {
        self.p.map.next(s, a) != s
    }

    /// The `distance` features (F = 3) of location s: (1, h(s) / h_max, [out-degree 2]),
    /// h(s) the fewest moves from s to the destination (h_max the largest finite one; a
    /// location that cannot reach it counts as h_max). Locations at the same distance with
    /// the same number of choices look alike: what a robot learns at one it applies at all.
    pub fn distance_features(&self) -> FeatureMap {
        let map = &self.p.map;
        let ns = map.out.len();
        // Breadth-first from the destination over the reversed edges.
        let mut h = vec![usize::MAX; ns];
        h[map.destination] = 0;
        let mut frontier = vec![map.destination];
        while !frontier.is_empty() {
            let mut next = Vec::new();
            for &t in &frontier {
                for s in 0..ns {
                    if h[s] == usize::MAX && map.out[s].contains(&t) {
                        h[s] = h[t] + 1;
                        next.push(s);
                    }
                }
            }
            frontier = next;
        }
        let h_max = h
            .iter()
            .filter(|&&x| x != usize::MAX)
            .max()
            .copied()
            .unwrap_or(0)
            .max(1);
        FeatureMap::shared(self.n, ns, 3, |s| {
            let hs = h[s].min(h_max) as f64 / h_max as f64;
            vec![1.0, hs, (map.out[s].len() == 2) as u8 as f64]
        })
    }
}

impl FactoredEnv for PathPlanning {
    fn name(&self) -> &'static str {
        "path_planning"
    }
    fn n_agents(&self) -> usize {
        self.n
    }
    fn n_states(&self) -> usize {
        self.p.map.out.len()
    }
    fn n_actions(&self) -> usize {
        N_ACTIONS
    }
    fn initial(&self, i: usize) -> &[(usize, f64)] {
        &self.initial[i]
    }
    fn transition(&self, _i: usize, s: usize, a: usize) -> &[(usize, f64)] {
        &self.transitions[s * N_ACTIONS + a]
    }
    fn reward_scope(&self, i: usize) -> &[usize] {
        &self.scope[i]
    }
    fn reward_form(&self) -> RewardForm {
        RewardForm::Pairwise
    }
    fn reward(&self, i: usize, local: &[LocalPair]) -> f64 {
        pairwise_reward(self, i, local)
    }
    /// The time cost: -r_eps, except at a free destination.
    fn unary(&self, _i: usize, (s, _a): LocalPair) -> f64 {
        if s == self.p.map.destination && self.p.arrival_is_free {
            0.0
        } else {
            -self.p.r_eps
        }
    }
    /// The collision charge: -w_c / N when i moves along the same edge as j at the same step.
    fn pairwise(&self, _i: usize, _j: usize, zi: LocalPair, zj: LocalPair) -> f64 {
        let same_edge = zi.0 == zj.0 && self.p.map.next(zi.0, zi.1) == self.p.map.next(zj.0, zj.1);
        if self.moves(zi) && same_edge {
            -self.p.w_c / self.p.collision_n as f64
        } else {
            0.0
        }
    }
    fn reward_bound(&self) -> f64 {
        self.p.r_eps + self.p.w_c
    }
    fn feature_names(&self) -> Vec<(&'static str, &'static str)> {
        vec![(
            "distance",
            "(1, moves to the destination / the most, [two out-edges]): F = 3",
        )]
    }
    fn named_features(&self, name: &str) -> Option<FeatureMap> {
        (name == "distance").then(|| self.distance_features())
    }
}
