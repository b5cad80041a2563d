//! The coupled softmax policy (paper Section VI-B, scenarios.md section 1):
//! pi_j(a | s) = softmax_a( z_j[s, a] ),
//! z_j[s, a] = w_self theta_j[s, a] + (1 - w_self) / |M_j| sum_{m in M_j} theta_m[s, a],
//! M_j = N^{kappa_p}_j \ {j}; for kappa_p = 0, M_j is empty and z_j = theta_j.
//!
//! The logits are linear in the parameters, so every gradient factors through
//! c_{jk} = d z_j / d theta_k:
//! grad_{theta_k} log pi_j(a | s) = c_{jk} (e_a - pi_j(. | s)) on row s, zero elsewhere.

use crate::model::graph::Graph;
#[cfg(test)]
use crate::model::params::Params;
use crate::model::params::Rows;

#[derive(Clone, Debug)]
pub struct CoupledSoftmax {
    n_states: usize,
    n_actions: usize,
    w_self: f64,
    /// others[j] = M_j, sorted.
    others: Vec<Vec<usize>>,
}

impl CoupledSoftmax {
    pub fn new(
        graph: &Graph,
        kappa_p: u32,
        w_self: f64,
        n_states: usize,
        n_actions: usize,
    ) -> CoupledSoftmax {
        let others = (0..graph.n())
            .map(|j| {
                graph
                    .k_hop(j, kappa_p)
                    .into_iter()
                    .filter(|&m| m != j)
                    .collect()
            })
            .collect();
        CoupledSoftmax {
            n_states,
            n_actions,
            w_self,
            others,
        }
    }

    pub fn n_states(&self) -> usize {
        self.n_states
    }

    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// d = |S| |A|, the length of theta_j.
    pub fn dim(&self) -> usize {
        self.n_states * self.n_actions
    }

    /// M_j = N^{kappa_p}_j \ {j}.
    pub fn others(&self, j: usize) -> &[usize] {
        &self.others[j]
    }

    /// c_{jk} = d z_j[s, a] / d theta_k[s, a].
    pub fn coupling(&self, j: usize, k: usize) -> f64 {
        let m = self.others[j].len();
        if m == 0 {
            return if k == j { 1.0 } else { 0.0 };
        }
        if k == j {
            self.w_self
        } else if self.others[j].binary_search(&k).is_ok() {
            (1.0 - self.w_self) / m as f64
        } else {
            0.0
        }
    }

    /// pi_j(. | s) under the parameter table `theta` (row m = theta_m), written to `out`.
    pub fn probs<R: Rows + ?Sized>(&self, j: usize, s: usize, theta: &R, out: &mut [f64]) {
        let range = s * self.n_actions..(s + 1) * self.n_actions;
        self.logits_into(j, theta, range, out);
        softmax_in_place(out);
    }

    /// The whole table pi_j(a | s), laid out [s * |A| + a].
    pub fn table<R: Rows + ?Sized>(&self, j: usize, theta: &R) -> Vec<f64> {
        let mut out = vec![0.0; self.dim()];
        self.table_into(j, theta, &mut out);
        out
    }

    /// `table` into a buffer of length d (no allocation).
    pub fn table_into<R: Rows + ?Sized>(&self, j: usize, theta: &R, out: &mut [f64]) {
        self.logits_into(j, theta, 0..self.dim(), out);
        for row in out.chunks_mut(self.n_actions) {
            softmax_in_place(row);
        }
    }

    /// z_j over the coordinates `range` of theta rows; the one definition of the logits.
    fn logits_into<R: Rows + ?Sized>(
        &self,
        j: usize,
        theta: &R,
        range: std::ops::Range<usize>,
        out: &mut [f64],
    ) {
        let own = &theta.row(j)[range.clone()];
        let m = self.others[j].len();
        if m == 0 {
            out.copy_from_slice(own);
            return;
        }
        out.fill(0.0);
        for &k in &self.others[j] {
            for (acc, x) in out.iter_mut().zip(&theta.row(k)[range.clone()]) {
                *acc += x;
            }
        }
        let c_other = (1.0 - self.w_self) / m as f64;
        for (z, x) in out.iter_mut().zip(own) {
            *z = self.w_self * x + c_other * *z;
        }
    }

    /// grad += scale * grad_{theta_k} log pi_j(a | s), given probs_s = pi_j(. | s).
    #[allow(clippy::too_many_arguments)] // the formula's own arguments, on the hot path
    pub fn add_grad_log_pi(
        &self,
        j: usize,
        k: usize,
        s: usize,
        a: usize,
        probs_s: &[f64],
        scale: f64,
        grad: &mut [f64],
    ) {
        let c = self.coupling(j, k) * scale;
        if c == 0.0 {
            return;
        }
        let row = &mut grad[s * self.n_actions..(s + 1) * self.n_actions];
        for (b, g) in row.iter_mut().enumerate() {
            let indicator = if b == a { 1.0 } else { 0.0 };
            *g += c * (indicator - probs_s[b]);
        }
    }
}

/// Numerically stable softmax.
pub fn softmax_in_place(x: &mut [f64]) {
    let max = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in x.iter_mut() {
        *v /= sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn grad_log_pi_matches_finite_differences() {
        let g = Graph::line(4).unwrap();
        let pol = CoupledSoftmax::new(&g, 2, 0.9, 2, 3);
        let mut theta = Params::zeros(4, 6);
        for (k, v) in theta.as_mut_slice().iter_mut().enumerate() {
            *v = ((k * 37 % 11) as f64 - 5.0) / 4.0;
        }
        let (j, s, a) = (1, 1, 2);
        let logp = |th: &Params| {
            let mut p = [0.0; 3];
            pol.probs(j, s, th, &mut p);
            p[a].ln()
        };
        let mut probs = [0.0; 3];
        pol.probs(j, s, &theta, &mut probs);
        for k in 0..4 {
            let mut grad = vec![0.0; 6];
            pol.add_grad_log_pi(j, k, s, a, &probs, 1.0, &mut grad);
            for x in 0..6 {
                let h = 1e-6;
                let mut tp = theta.clone();
                tp.row_mut(k)[x] += h;
                let mut tm = theta.clone();
                tm.row_mut(k)[x] -= h;
                let fd = (logp(&tp) - logp(&tm)) / (2.0 * h);
                assert!(
                    (fd - grad[x]).abs() < 1e-8,
                    "k={k} x={x}: fd {fd} vs {}",
                    grad[x]
                );
            }
        }
        // Agent 3 is 2 hops from 1: coupled; kappa_p = 2 reaches it.
        assert!(pol.coupling(1, 3) > 0.0);
        assert_eq!(pol.coupling(0, 3), 0.0);
    }

    #[test]
    fn kappa_zero_is_independent_softmax() {
        let g = Graph::line(3).unwrap();
        let pol = CoupledSoftmax::new(&g, 0, 0.9, 1, 3);
        let theta = Params::from_rows(&[vec![1.0, 0.0, 0.0], vec![9.0, 9.0, 0.0], vec![0.0; 3]]);
        let mut p = [0.0; 3];
        pol.probs(0, 0, &theta, &mut p);
        let e = 1f64.exp();
        assert!((p[0] - e / (e + 2.0)).abs() < 1e-15);
        assert_eq!(pol.coupling(0, 0), 1.0);
        assert_eq!(pol.coupling(0, 1), 0.0);
    }
}
