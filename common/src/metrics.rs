//! The run metrics shared by the in-process runner and the networked monitor: one format for
//! `metrics.csv`, one definition of each metric.

use crate::params::{distance, Params};

/// Columns of metrics.csv. Row t is taken after t completed iterations (t = 0: before any):
/// - `iteration`: t;
/// - `J`: the exact objective J(theta_{t+1}) of the parameters after t updates;
/// - `grad_norm`: ||grad J(theta_{t+1})||, exact;
/// - `estimation_error`: (1/N^2) sum_{i,j} ||theta-hat^i_{j,t} - theta_{j,t}||, the estimates
///   agents acted on in iteration t against the true parameters of that iteration (0 at t = 0);
/// - `wall_time_s`: seconds since the run started (evaluation time included).
pub const METRICS_HEADER: &str = "iteration,J,grad_norm,estimation_error,wall_time_s";

/// (1/N^2) sum_{i,j} ||theta-hat^i_j - theta_j||, with `estimates[i]` = theta-hat^i.
pub fn estimation_error<'a>(estimates: impl Iterator<Item = &'a Params>, theta: &Params) -> f64 {
    let n = theta.n();
    let mut total = 0.0;
    for est in estimates {
        for j in 0..n {
            total += distance(est.row(j), theta.row(j));
        }
    }
    total / (n * n) as f64
}

/// One metrics.csv line.
pub fn csv_row(r: &[f64; 5]) -> String {
    format!("{},{},{},{},{:.3}", r[0], r[1], r[2], r[3], r[4])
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
