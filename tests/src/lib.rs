//! Test support: loading the shipped scenarios, and the statistics of the unbiasedness tests
//! (sample moments, a symmetric eigensolver, chi-square and normal tail quantiles).

pub mod deploy;

use common::protocol::scenario::{ScenarioSpec, Setup};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The bits of a parameter table (bit-identity checks compare these).
pub fn param_bits(p: &common::model::params::Params) -> Vec<u64> {
    p.as_slice().iter().map(|x| x.to_bits()).collect()
}

/// The bits of an in-process run's current theta.
pub fn theta_bits(sim: &common::run::sim::InProcess) -> Vec<u64> {
    param_bits(&sim.thetas())
}

/// An in-process run of `iterations` on a clean network (no input may be dropped).
pub fn clean_run(s: &Arc<Setup>, iterations: u64) -> common::run::sim::InProcess {
    let mut sim = common::run::sim::InProcess::new(s.clone());
    for _ in 0..iterations {
        sim.run_iteration().unwrap();
    }
    assert_eq!(sim.stats().dropped, 0, "{:?}", sim.stats().drop_reasons);
    sim
}

/// Path of a shipped scenario file.
pub fn scenario_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios")
        .join(format!("{name}.json"))
}

pub fn spec(name: &str) -> ScenarioSpec {
    ScenarioSpec::from_file(&scenario_path(name)).unwrap_or_else(|e| panic!("{e}"))
}

/// A shipped scenario with its environment written as tabular tables (`dscp tabular`): the
/// same MDP.
pub fn as_tables(name: &str) -> ScenarioSpec {
    let base = spec(name);
    let setup = base.build().unwrap_or_else(|e| panic!("{e}"));
    let tables =
        common::model::env::tabular::to_spec(setup.env.as_ref()).unwrap_or_else(|e| panic!("{e}"));
    let mut tab = base.clone();
    tab.environment = common::protocol::scenario::EnvSpec::Tabular(tables);
    tab
}

pub fn setup(name: &str) -> Arc<Setup> {
    Arc::new(spec(name).build().unwrap_or_else(|e| panic!("{e}")))
}

/// Running sums for the mean and covariance of K-dimensional samples.
pub struct Moments {
    pub k: usize,
    pub m: u64,
    sum: Vec<f64>,
    outer: Vec<f64>,
}

impl Moments {
    pub fn new(k: usize) -> Moments {
        Moments {
            k,
            m: 0,
            sum: vec![0.0; k],
            outer: vec![0.0; k * k],
        }
    }

    pub fn add(&mut self, x: &[f64]) {
        self.m += 1;
        for a in 0..self.k {
            self.sum[a] += x[a];
            if x[a] != 0.0 {
                for b in 0..self.k {
                    self.outer[a * self.k + b] += x[a] * x[b];
                }
            }
        }
    }

    pub fn mean(&self) -> Vec<f64> {
        self.sum.iter().map(|s| s / self.m as f64).collect()
    }

    /// Sample covariance (divisor m - 1).
    pub fn covariance(&self) -> Vec<f64> {
        let m = self.m as f64;
        let mean = self.mean();
        let mut c = vec![0.0; self.k * self.k];
        for a in 0..self.k {
            for b in 0..self.k {
                c[a * self.k + b] =
                    (self.outer[a * self.k + b] - m * mean[a] * mean[b]) / (m - 1.0);
            }
        }
        c
    }
}

/// Eigen-decomposition of a symmetric k x k matrix by cyclic Jacobi rotations:
/// (eigenvalues, eigenvectors as columns of a row-major k x k matrix).
pub fn symmetric_eigen(a: &[f64], k: usize) -> (Vec<f64>, Vec<f64>) {
    let mut a = a.to_vec();
    let mut v = vec![0.0; k * k];
    for i in 0..k {
        v[i * k + i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..k)
            .flat_map(|i| (0..k).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * k + j].powi(2))
            .sum();
        let diag: f64 = (0..k).map(|i| a[i * k + i].powi(2)).sum();
        if off <= 1e-30 * diag.max(1e-300) {
            break;
        }
        for p in 0..k {
            for q in p + 1..k {
                let apq = a[p * k + q];
                if apq.abs() < 1e-300 {
                    continue;
                }
                let theta = (a[q * k + q] - a[p * k + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for r in 0..k {
                    let (arp, arq) = (a[r * k + p], a[r * k + q]);
                    a[r * k + p] = c * arp - s * arq;
                    a[r * k + q] = s * arp + c * arq;
                }
                for r in 0..k {
                    let (apr, aqr) = (a[p * k + r], a[q * k + r]);
                    a[p * k + r] = c * apr - s * aqr;
                    a[q * k + r] = s * apr + c * aqr;
                }
                for r in 0..k {
                    let (vrp, vrq) = (v[r * k + p], v[r * k + q]);
                    v[r * k + p] = c * vrp - s * vrq;
                    v[r * k + q] = s * vrp + c * vrq;
                }
            }
        }
    }
    ((0..k).map(|i| a[i * k + i]).collect(), v)
}

/// ln Gamma(x), Lanczos (g = 7, n = 9), |error| < 1e-13 for x > 0.
pub fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + 7.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularised upper incomplete gamma Q(a, x) = Gamma(a, x) / Gamma(a).
pub fn gamma_q(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 1.0;
    }
    if x < a + 1.0 {
        // Series for P(a, x).
        let (mut sum, mut term, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        1.0 - sum * (-x + a * x.ln() - ln_gamma(a)).exp()
    } else {
        // Lentz continued fraction for Q(a, x).
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-16 {
                break;
            }
        }
        (-x + a * x.ln() - ln_gamma(a)).exp() * h
    }
}

/// P(chi2_dof > x).
pub fn chi2_tail(x: f64, dof: f64) -> f64 {
    gamma_q(dof / 2.0, x / 2.0)
}

/// P(|Z| > z) for a standard normal Z: erfc(z / sqrt 2) = Q(1/2, z^2 / 2).
pub fn normal_two_sided_tail(z: f64) -> f64 {
    gamma_q(0.5, z * z / 2.0)
}

/// The x with tail(x) = alpha, for a decreasing tail function, by bisection.
pub fn tail_quantile(alpha: f64, tail: impl Fn(f64) -> f64) -> f64 {
    let (mut lo, mut hi) = (0.0, 1.0);
    while tail(hi) > alpha {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if tail(mid) > alpha {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The outcome of comparing the sample mean of an estimator with an exact vector.
#[derive(Debug, Clone)]
pub struct MeanTest {
    pub samples: u64,
    /// Coordinates with non-zero variance.
    pub coordinates: usize,
    /// sum_k z_k^2 / coordinates (correlated coordinates: for information only).
    pub naive_chi2_per_dof: f64,
    /// max_k |z_k| and its Bonferroni threshold at false-alarm probability alpha.
    pub max_abs_z: f64,
    pub max_z_threshold: f64,
    /// Hotelling's statistic m d' S^+ d on the rank-r subspace of the sample covariance, its
    /// degrees of freedom r and the chi2_r threshold at alpha.
    pub hotelling: f64,
    pub rank: usize,
    pub hotelling_threshold: f64,
    /// Coordinates whose variance is zero but whose mean differs from the exact value.
    pub degenerate_mismatch: usize,
    /// The trace of the sample covariance (the estimator's total variance).
    pub total_variance: f64,
}

impl MeanTest {
    pub fn rejects(&self) -> bool {
        self.max_abs_z > self.max_z_threshold
            || self.hotelling > self.hotelling_threshold
            || self.degenerate_mismatch > 0
    }
}

/// Compares sample means with `exact`, at false-alarm probability `alpha` for each statistic.
pub fn mean_test(m: &Moments, exact: &[f64], alpha: f64) -> MeanTest {
    let k = m.k;
    let mean = m.mean();
    let cov = m.covariance();
    let n = m.m as f64;
    let diff: Vec<f64> = mean.iter().zip(exact).map(|(a, b)| a - b).collect();
    let mut coords = 0;
    let mut naive = 0.0;
    let mut max_z: f64 = 0.0;
    let mut degenerate = 0;
    for a in 0..k {
        let var = cov[a * k + a];
        if var > 1e-300 {
            coords += 1;
            let z = diff[a] / (var / n).sqrt();
            naive += z * z;
            max_z = max_z.max(z.abs());
        } else if diff[a].abs() > 1e-12 {
            degenerate += 1;
        }
    }
    let (vals, vecs) = symmetric_eigen(&cov, k);
    let top = vals.iter().copied().fold(0.0, f64::max);
    let mut hotelling = 0.0;
    let mut rank = 0;
    for (c, &lambda) in vals.iter().enumerate() {
        if lambda > 1e-10 * top {
            rank += 1;
            let proj: f64 = (0..k).map(|r| vecs[r * k + c] * diff[r]).sum();
            hotelling += n * proj * proj / lambda;
        }
    }
    let bonferroni = alpha / coords.max(1) as f64;
    MeanTest {
        samples: m.m,
        coordinates: coords,
        naive_chi2_per_dof: naive / coords.max(1) as f64,
        max_abs_z: max_z,
        max_z_threshold: tail_quantile(bonferroni, normal_two_sided_tail),
        hotelling,
        rank,
        hotelling_threshold: tail_quantile(alpha, |x| chi2_tail(x, rank as f64)),
        degenerate_mismatch: degenerate,
        total_variance: (0..k).map(|a| cov[a * k + a]).sum(),
    }
}

/// The paper scenario's membership changes used by the tests, at iterations `at`: agent 4
/// leaves, a new agent 10 joins between 3 and 5, the edge (0, 7) is added, and agent 4 comes
/// back (as a join, from theta = 0) next to 9.
pub fn paper_churn(at: [u64; 4]) -> Vec<common::protocol::membership::Change> {
    use common::protocol::membership::{Change, EdgeChange, Join};
    vec![
        Change {
            at: at[0],
            leave: vec![4],
            ..Change::default()
        },
        Change {
            at: at[1],
            join: vec![Join {
                id: 10,
                edges: vec![(10, 3), (10, 5)],
                theta: None,
            }],
            ..Change::default()
        },
        Change {
            at: at[2],
            edges: Some(EdgeChange {
                add: vec![(0, 7)],
                remove: vec![],
            }),
            ..Change::default()
        },
        Change {
            at: at[3],
            join: vec![Join {
                id: 4,
                edges: vec![(4, 9)],
                theta: None,
            }],
            ..Change::default()
        },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_tables() {
        // chi2_1 at 0.05 is 3.841459; chi2_10 at 0.01 is 23.209251; z at two-sided 0.05 is 1.959964.
        assert!((tail_quantile(0.05, |x| chi2_tail(x, 1.0)) - 3.841459).abs() < 1e-5);
        assert!((tail_quantile(0.01, |x| chi2_tail(x, 10.0)) - 23.209251).abs() < 1e-5);
        assert!((tail_quantile(0.05, normal_two_sided_tail) - 1.959964).abs() < 1e-5);
    }

    #[test]
    fn eigen_reconstructs() {
        let a = [4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 1.0];
        let (vals, v) = symmetric_eigen(&a, 3);
        for r in 0..3 {
            for c in 0..3 {
                let x: f64 = (0..3).map(|e| v[r * 3 + e] * vals[e] * v[c * 3 + e]).sum();
                assert!((x - a[r * 3 + c]).abs() < 1e-12);
            }
        }
    }
}
