//! The run metrics shared by the in-process runner and the networked monitor: one format for
//! `metrics.csv`, one definition of each metric.

use crate::params::{distance, HeldRows, Params};
use crate::scenario::Setup;

/// Columns of metrics.csv. Row t is taken after t completed iterations (t = 0: before any):
/// - `iteration`: t;
/// - `J`: the exact objective J(theta_{t+1}) of the parameters after t updates;
/// - `grad_norm`: ||grad J(theta_{t+1})||, exact;
/// - `estimation_error`: the mean of ||theta-hat^i_{j,t} - theta_{j,t}|| over the pairs
///   (i, j) that are estimated, for the estimates agents acted on in iteration t against the
///   true parameters of that iteration (0 at t = 0): all N^2 pairs with the paper's push-sum
///   (the paper's (1/N^2) sum_{i,j}), the pairs j in N^R_i with the localized one;
/// - `wall_time_s`: seconds since the run started (evaluation time included);
/// - `estimation_error_used`: the same mean over the pairs an agent's update reads,
///   j in N^{2 kappa_p}_i, for either variant (comparable between them).
pub const METRICS_HEADER: &str =
    "iteration,J,grad_norm,estimation_error,wall_time_s,estimation_error_used";

/// The two estimation errors of one iteration (see `METRICS_HEADER`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EstimationError {
    /// Over every estimated pair.
    pub held: f64,
    /// Over the pairs j in N^{2 kappa_p}_i.
    pub used: f64,
}

/// The estimation errors of the estimates `(i, theta-hat^i)` against the true `theta`.
pub fn estimation_error<'a>(
    setup: &Setup,
    estimates: impl Iterator<Item = (usize, &'a HeldRows)>,
    theta: &Params,
) -> EstimationError {
    let (mut held, mut held_n, mut used, mut used_n) = (0.0, 0usize, 0.0, 0usize);
    for (i, est) in estimates {
        for (k, &j) in est.ids().iter().enumerate() {
            held += distance(est.table().row(k), theta.row(j));
            held_n += 1;
        }
        for j in setup.graph.k_hop(i, 2 * setup.spec.kappa_p) {
            let row = est.get(j).expect("every variant holds N^{2 kappa_p}_i");
            used += distance(row, theta.row(j));
            used_n += 1;
        }
    }
    EstimationError {
        held: held / held_n.max(1) as f64,
        used: used / used_n.max(1) as f64,
    }
}

/// One metrics.csv row: iteration, J, grad_norm, estimation_error, wall_time_s,
/// estimation_error_used.
pub type Row = [f64; 6];

/// One metrics.csv line.
pub fn csv_row(r: &Row) -> String {
    format!("{},{},{},{},{:.3},{}", r[0], r[1], r[2], r[3], r[4], r[5])
}

/// Peak resident memory (VmHWM) of the calling process in MiB, from /proc (Linux only). The
/// one process-level reading here; the cores never call it.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace()
        .nth(1)?
        .parse::<f64>()
        .ok()
        .map(|kb| kb / 1024.0)
}
