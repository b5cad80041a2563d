//! `dscp bench --shape`: what policies over features cost against a table of the same size.
//! One generated problem (issue 31, the RESCO grid4x4 shape): 16 agents on a 4 x 4 grid,
//! |S| = 33 local states, |A| = 8 actions, random sparse transitions and rewards; once with
//! the paper's table (one-hot, d = |S| |A| = 264) and once with a dense random feature
//! matrix of F = 33 (d = F |A| = 264 too). The push-sum, the relay and the rollout are the
//! same work in both; what differs is the policy: indexing a row against F |A|
//! multiply-adds per logit, and grad log pi over F features.

use common::protocol::scenario::ScenarioSpec;
use serde_json::json;

/// |S| and F of the generated problem (sumo-rl's grid4x4 observation: 33 numbers).
pub const N_STATES: usize = 33;
/// |A| (a signal's green phases, padded to 8).
pub const N_ACTIONS: usize = 8;
/// Next states reachable from each (s, a).
const BRANCHING: usize = 3;

/// SplitMix64: the generated tables are the same on every machine.
struct Draws(u64);

impl Draws {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        ((self.next() * n as f64) as usize).min(n - 1)
    }
}

/// The grid4x4-shaped problem on the paper scenario's settings (gamma, kappa_p, kappa_r,
/// w_self, step size), as tables; `features`: with a dense F = |S| matrix.
pub fn grid4x4_shape(paper: &ScenarioSpec, features: bool) -> Result<ScenarioSpec, String> {
    let mut d = Draws(4242);
    let transition: Vec<Vec<Vec<f64>>> = (0..N_STATES)
        .map(|_| {
            (0..N_ACTIONS)
                .map(|_| {
                    let mut p = vec![0.0; N_STATES];
                    for _ in 0..BRANCHING {
                        p[d.below(N_STATES)] += 1.0 / BRANCHING as f64;
                    }
                    p
                })
                .collect()
        })
        .collect();
    let unary: Vec<Vec<f64>> = (0..N_STATES)
        .map(|_| (0..N_ACTIONS).map(|_| -d.next()).collect())
        .collect();
    let mut v = serde_json::to_value(paper).map_err(|e| e.to_string())?;
    v["name"] = json!(if features {
        "shape-features"
    } else {
        "shape-table"
    });
    v["graph"] = json!({"kind": "grid", "rows": 4, "cols": 4});
    v["environment"] = json!({
        "kind": "tabular",
        "n_states": N_STATES,
        "n_actions": N_ACTIONS,
        "initial": vec![1.0 / N_STATES as f64; N_STATES],
        "transition": transition,
        "unary": unary,
    });
    if features {
        let matrix: Vec<Vec<f64>> = (0..N_STATES)
            .map(|_| (0..N_STATES).map(|_| d.next()).collect())
            .collect();
        v["features"] = json!({ "matrix": matrix });
    }
    ScenarioSpec::from_json(&v.to_string()).map_err(|e| e.to_string())
}
