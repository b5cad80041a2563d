//! What the report says of the runs: J(0) and J* of a class, the rows summarised over seeds
//! (final J, fractions of J* - J(0), iterations and environment steps to 95%).

use super::{Results, Rows};
use common::protocol::scenario::{ScenarioSpec, Setup};
use common::run::baselines::ascend_to_stationary;
use std::collections::BTreeMap;

/// Every (method family, setting) of one part of the report, summarised over its seeds.
pub(super) type Part = BTreeMap<(String, String), Summary>;

/// J(0) and J* of a scenario: the optimum of the DSCP policy class (kappa_p of the scenario).
#[derive(Clone, Copy, Debug)]
pub(super) struct Optimum {
    pub(super) j0: f64,
    pub(super) j_star: f64,
    pub(super) steps: u64,
    pub(super) converged: bool,
}

pub(super) fn optimum(spec: &ScenarioSpec, evaluations: u64) -> Result<Optimum, String> {
    let setup: Setup = spec.build().map_err(|e| e.to_string())?;
    let j0 = common::learn::exact::objective(
        setup.problem(),
        &common::model::params::Params::zeros(setup.n(), setup.dim()),
    );
    // Steps capped at 64: without a cap the line search saturates the softmax on a plateau
    // (docs/REPRODUCTION.md, "The optimum of the policy class").
    let found = ascend_to_stationary(
        &setup,
        common::model::params::Params::zeros(setup.n(), setup.dim()),
        1e-4,
        64.0,
        evaluations,
        |_, _, _, _| {},
    );
    Ok(Optimum {
        j0,
        j_star: found.objective,
        steps: found.steps,
        converged: found.converged,
    })
}

/// The first row at which J - J(0) reaches 95% of `target - J(0)`.
fn first_95(rows: &Rows, target: f64) -> Option<&[f64; 5]> {
    let j0 = rows[0][1];
    if target <= j0 {
        return None;
    }
    rows.iter().find(|r| r[1] - j0 >= 0.95 * (target - j0))
}

/// Iterations to 95% of the run's own final improvement (the paper's "stabilises").
fn t95_final(rows: &Rows) -> f64 {
    first_95(rows, rows[rows.len() - 1][1]).map_or(f64::NAN, |r| r[0])
}

pub(super) fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64
    } else {
        0.0
    };
    (m, var.sqrt())
}

/// What the report says of one (part, family, setting) over its seeds.
pub(super) struct Summary {
    pub(super) runs: Vec<Rows>,
    pub(super) final_j: (f64, f64),
    /// mean final (J - J(0)) / (J* - J(0)).
    pub(super) fraction: f64,
    pub(super) t95_final: (f64, f64),
    /// Seeds that reached 95% of J* - J(0), and the mean iterations and env steps they took.
    pub(super) reached: usize,
    pub(super) t95_star: f64,
    pub(super) steps95_star: f64,
}

fn summarise(runs: Vec<Rows>, opt: Optimum) -> Summary {
    let finals: Vec<f64> = runs.iter().map(|r| r[r.len() - 1][1]).collect();
    let final_j = mean_sd(&finals);
    let hits: Vec<[f64; 5]> = runs
        .iter()
        .filter_map(|r| first_95(r, opt.j_star).copied())
        .collect();
    Summary {
        final_j,
        fraction: (final_j.0 - opt.j0) / (opt.j_star - opt.j0),
        t95_final: mean_sd(&runs.iter().map(t95_final).collect::<Vec<_>>()),
        reached: hits.len(),
        t95_star: mean_sd(&hits.iter().map(|r| r[0]).collect::<Vec<_>>()).0,
        steps95_star: mean_sd(&hits.iter().map(|r| r[4]).collect::<Vec<_>>()).0,
        runs,
    }
}

/// Every (family, setting) of one part, summarised.
pub(super) fn part(results: &Results, name: &str, opt: Optimum) -> Part {
    let mut g: BTreeMap<(String, String), Vec<Rows>> = BTreeMap::new();
    for ((p, f, s, _), rows) in results {
        if p == name {
            g.entry((f.clone(), s.clone()))
                .or_default()
                .push(rows.clone());
        }
    }
    g.into_iter()
        .map(|(k, runs)| (k, summarise(runs, opt)))
        .collect()
}
