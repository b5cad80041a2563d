//! The run metrics shared by the in-process runner and the networked monitor: one format for
//! `metrics.csv`, one definition of each metric.

use crate::model::params::{distance, HeldRows, Params};
use crate::protocol::scenario::Setup;
use serde::{Deserialize, Serialize};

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
///   j in N^{2 kappa_p}_i, for either variant (comparable between them);
/// - `J_mc`, `J_mc_se`: the Monte Carlo estimate of J from the episodes of the iterations
///   since the row before (`ReturnWindow`), and its standard error (NaN at t = 0, and the
///   error NaN with one episode). `J` and `grad_norm` are NaN where no exact evaluation
///   exists (a served model): then `J_mc` is the objective's only reading.
pub const METRICS_HEADER: &str =
    "iteration,J,grad_norm,estimation_error,wall_time_s,estimation_error_used,J_mc,J_mc_se,epoch,members";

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

/// One metrics.csv row, in `METRICS_HEADER` order.
/// `epoch` is the first iteration of the membership epoch the row's iteration ran under (1
/// without membership changes) and `members` the number of members then.
pub type Row = [f64; ROW_LEN];

/// Values in a metrics row.
pub const ROW_LEN: usize = 10;

/// One metrics.csv line.
pub fn csv_row(r: &Row) -> String {
    format!(
        "{},{},{},{},{:.3},{},{},{},{},{}",
        r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9]
    )
}

/// The episode returns G_t (`EnvCore::last_return`) of the iterations not yet in a row:
/// E[G_t] = J of the policies acted on in iteration t (P(T1 >= tau) = gamma^tau), so their
/// mean over a window of iterations is a Monte Carlo J of that window, with standard error
/// sd / sqrt(k). Keyed by iteration, so a copy after a replay counts once.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReturnWindow {
    returns: std::collections::BTreeMap<u64, f64>,
    /// The returns the last `take` removed, by the row's iteration (`untake`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    last_taken: Option<(u64, std::collections::BTreeMap<u64, f64>)>,
}

impl ReturnWindow {
    pub fn push(&mut self, t: u64, g: f64) {
        self.returns.insert(t, g);
    }

    /// Drops the returns of iterations t and later (a membership decision redoes them).
    pub fn truncate(&mut self, t: u64) {
        self.returns.retain(|&k, _| k < t);
    }

    /// Puts back the returns that the last `take`, for the row of iteration `upto`, removed
    /// (that row is being redone); false if the last take was for another row.
    pub fn untake(&mut self, upto: u64) -> bool {
        match self.last_taken.take() {
            Some((u, taken)) if u == upto => {
                self.returns.extend(taken);
                true
            }
            other => {
                self.last_taken = other;
                false
            }
        }
    }

    /// (J_mc, J_mc_se) over the iterations in (after, upto], which leave the window (NaN
    /// without any; the error NaN with one).
    pub fn take(&mut self, after: u64, upto: u64) -> (f64, f64) {
        let window: Vec<f64> = self
            .returns
            .range(after + 1..=upto)
            .map(|(_, &g)| g)
            .collect();
        let taken = self
            .returns
            .range(after + 1..=upto)
            .map(|(&t, &g)| (t, g))
            .collect();
        self.last_taken = Some((upto, taken));
        self.returns.retain(|&t, _| t <= after || t > upto);
        let k = window.len() as f64;
        if window.is_empty() {
            return (f64::NAN, f64::NAN);
        }
        let mean = window.iter().sum::<f64>() / k;
        let var = window.iter().map(|g| (g - mean) * (g - mean)).sum::<f64>() / (k - 1.0);
        (mean, (var / k).sqrt())
    }
}

/// The evaluation point before t, for points every `every` iterations and at the end.
pub fn previous_point(t: u64, every: u64) -> u64 {
    let every = every.max(1);
    match t % every {
        0 => t.saturating_sub(every),
        r => t - r,
    }
}

/// Rows in checkpoints: NaN (no value) is written as null, which JSON can hold.
pub mod rows_serde {
    use super::Row;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(rows: &[Row], s: S) -> Result<S::Ok, S::Error> {
        let v: Vec<Vec<Option<f64>>> = rows
            .iter()
            .map(|r| r.iter().map(|x| (!x.is_nan()).then_some(*x)).collect())
            .collect();
        v.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Row>, D::Error> {
        let v: Vec<Vec<Option<f64>>> = Vec::deserialize(d)?;
        v.into_iter()
            .map(|r| {
                let n = r.len();
                let mut row = [f64::NAN; super::ROW_LEN];
                if n > row.len() {
                    return Err(serde::de::Error::custom(format!(
                        "a metrics row of {n} values, expected at most {}",
                        super::ROW_LEN
                    )));
                }
                for (x, v) in row.iter_mut().zip(r) {
                    *x = v.unwrap_or(f64::NAN);
                }
                Ok(row)
            })
            .collect()
    }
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
