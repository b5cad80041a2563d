//! The coupled softmax policy (paper Section VI-B, scenarios.md section 1):
//! pi_j(a | s) = softmax_a( z_j[s, a] ),
//! z_j[s, a] = w_self theta_j[s, a] + (1 - w_self) / |M_j| sum_{m in M_j} theta_m[s, a],
//! M_j = N^{kappa_p}_j \ {j}; for kappa_p = 0, M_j is empty and z_j = theta_j.
//!
//! The logits are linear in the parameters, so every gradient factors through
//! c_{jk} = d z_j / d theta_k:
//! grad_{theta_k} log pi_j(a | s) = c_{jk} (e_a - pi_j(. | s)) on row s, zero elsewhere.
//!
//! Beyond the paper's tables (`features`): with a feature map phi_j(s) in R^F,
//! z_j(s, a) = phi_j(s)^T (w_self theta_j[:, a] + (1 - w_self) / |M_j| sum_{m in M_j} theta_m[:, a]),
//! theta_j in R^{F x |A|} laid out [f * |A| + a], and
//! grad_{theta_k} log pi_j(a | s) = c_{jk} phi_j(s) (e_a - pi_j(. | s))^T.
//! The one-hot map is the table (computed by indexing, bit for bit as before). A mask of
//! valid actions per agent (`with_valid_actions`) gives the invalid ones the logit -inf:
//! probability 0, and a zero gradient column, so the softmax runs over the valid ones only.
//!
//! With action-dependent features (`with_action_features`, the scenario's `action_features`):
//! phi_j(s) holds |A| blocks of P = F / |A| numbers, phi_j(s, a) = phi_j(s)[a P .. (a + 1) P],
//! and the parameters are shared by the actions (Sutton and Barto, sec. 13.7):
//! z_j(s, a) = phi_j(s, a)^T (w_self theta_j + (1 - w_self) / |M_j| sum_{m in M_j} theta_m),
//! theta_j in R^P, and
//! grad_{theta_k} log pi_j(a | s) = c_{jk} (phi_j(s, a) - sum_b pi_j(b | s) phi_j(s, b)).

use crate::model::features::FeatureMap;
use crate::model::graph::Graph;
#[cfg(test)]
use crate::model::params::Params;
use crate::model::params::Rows;
use std::sync::Arc;

#[derive(Clone, Debug)]
pub struct CoupledSoftmax {
    n_states: usize,
    n_actions: usize,
    w_self: f64,
    /// others[j] = M_j, sorted (shared: an observed map's iteration clones the policy).
    others: Arc<[Vec<usize>]>,
    features: FeatureMap,
    /// valid[j][a]: may agent j take action a (None: every action of every agent).
    valid: Option<Arc<[Vec<bool>]>>,
    /// phi_j(s) is |A| blocks, one per action, and theta_j one block shared by them all.
    per_action: bool,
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
            .collect::<Vec<Vec<usize>>>()
            .into();
        CoupledSoftmax {
            n_states,
            n_actions,
            w_self,
            others,
            features: FeatureMap::one_hot(n_states),
            valid: None,
            per_action: false,
        }
    }

    /// The same coupling with action-dependent features: phi_j(s) is read as |A| blocks of
    /// P = F / |A| features, one per action, and theta_j in R^P is shared by the actions.
    /// Refused for the one-hot map (a table has no per-action blocks) and when |A| does not
    /// divide F.
    pub fn with_action_features(mut self) -> Result<CoupledSoftmax, String> {
        let (f, na) = (self.features.n_features(), self.n_actions);
        if self.features.is_one_hot() {
            return Err("needs a feature map (a table has no per-action features)".into());
        }
        if f % na != 0 {
            return Err(format!(
                "the features hold one block per action, so F = {f} must be a multiple of \
                 |A| = {na}"
            ));
        }
        self.per_action = true;
        Ok(self)
    }

    /// The same coupling over the feature map `features` (of the same |S|).
    pub fn with_features(mut self, features: FeatureMap) -> CoupledSoftmax {
        assert_eq!(
            features.n_states(),
            self.n_states,
            "a map of the policy's states"
        );
        self.features = features;
        self
    }

    /// The same policy over the rows of one iteration of an observed map
    /// (`FeatureMap::episode`): states are then indices into them.
    pub fn with_episode(&self, rows: FeatureMap) -> CoupledSoftmax {
        assert!(self.features.is_observed(), "an observed map's policy");
        assert!(
            matches!(rows, FeatureMap::Episode { .. }),
            "an iteration's rows"
        );
        assert_eq!(rows.n_features(), self.features.n_features(), "F");
        CoupledSoftmax {
            n_states: rows.n_states(),
            features: rows,
            ..self.clone()
        }
    }

    /// Only the actions `valid[j]` marks are open to agent j (one mask of |A| per agent,
    /// each with at least one valid action).
    pub fn with_valid_actions(mut self, valid: Vec<Vec<bool>>) -> CoupledSoftmax {
        assert_eq!(valid.len(), self.others.len(), "a mask per agent");
        assert!(
            valid
                .iter()
                .all(|m| m.len() == self.n_actions && m.iter().any(|&v| v)),
            "|A| entries per mask, one valid at least"
        );
        self.valid = Some(Arc::from(valid));
        self
    }

    /// Independent policies (kappa_p = 0, w_self = 1) over the same features and masks: the
    /// class the actor-critic baselines learn in.
    pub fn independent(&self, graph: &Graph) -> CoupledSoftmax {
        CoupledSoftmax {
            features: self.features.clone(),
            valid: self.valid.clone(),
            per_action: self.per_action,
            ..CoupledSoftmax::new(graph, 0, 1.0, self.n_states, self.n_actions)
        }
    }

    pub fn features(&self) -> &FeatureMap {
        &self.features
    }

    /// May agent j take action a?
    pub fn is_valid(&self, j: usize, a: usize) -> bool {
        a < self.n_actions && self.valid.as_ref().is_none_or(|v| v[j][a])
    }

    pub fn n_states(&self) -> usize {
        self.n_states
    }

    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// F: |S| for a table (the one-hot map).
    pub fn n_features(&self) -> usize {
        self.features.n_features()
    }

    /// d = F |A|, the length of theta_j (|S| |A| for a table; F / |A| with action features).
    pub fn dim(&self) -> usize {
        match self.per_action {
            true => self.n_features() / self.n_actions,
            false => self.n_features() * self.n_actions,
        }
    }

    /// |S| |A|: the length of a table of pi_j(a | s) (`table`).
    pub fn table_len(&self) -> usize {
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
        match self.features.row(j, s) {
            None => {
                let range = s * self.n_actions..(s + 1) * self.n_actions;
                self.logits_into(j, theta, range, out);
            }
            Some(phi) if self.per_action => {
                let mut mixed = vec![0.0; self.dim()];
                self.mixed_into(j, theta, &mut mixed);
                action_logits(&mixed, phi, out);
            }
            Some(phi) => self.feature_logits(j, theta, phi, out),
        }
        self.mask(j, out);
        softmax_in_place(out);
    }

    /// The whole table pi_j(a | s), laid out [s * |A| + a].
    pub fn table<R: Rows + ?Sized>(&self, j: usize, theta: &R) -> Vec<f64> {
        let mut out = vec![0.0; self.table_len()];
        self.table_into(j, theta, &mut out);
        out
    }

    /// `table` into a buffer of length |S| |A| (no allocation for a table policy).
    pub fn table_into<R: Rows + ?Sized>(&self, j: usize, theta: &R, out: &mut [f64]) {
        if self.features.is_one_hot() {
            self.logits_into(j, theta, 0..self.dim(), out);
        } else {
            // The mixed parameters once (as a table's logits), then phi(s)^T of them per
            // state: (1 + |M_j|) d + |S| F |A| operations instead of |S| (1 + |M_j|) F |A|.
            let mut mixed = vec![0.0; self.dim()];
            self.mixed_into(j, theta, &mut mixed);
            let na = self.n_actions;
            for (s, z) in out.chunks_mut(na).enumerate() {
                let phi = self.features.row(j, s).expect("a matrix map");
                self.logits_of_vector(&mixed, phi, z);
            }
        }
        for row in out.chunks_mut(self.n_actions) {
            self.mask(j, row);
            softmax_in_place(row);
        }
    }

    /// The mixed parameters w_self theta_j + (1 - w_self)/|M_j| sum_m theta_m (d numbers):
    /// agent j's logits are phi^T of them.
    pub fn mixed_into<R: Rows + ?Sized>(&self, j: usize, theta: &R, out: &mut [f64]) {
        self.logits_into(j, theta, 0..self.dim(), out);
    }

    /// pi_j(. | phi) from the mixed parameters (`mixed_into`) and a feature vector phi: the
    /// same arithmetic, so the same bits, as `table_into` over a map whose row is phi.
    pub fn probs_of_vector(&self, j: usize, mixed: &[f64], phi: &[f64], out: &mut [f64]) {
        self.logits_of_vector(mixed, phi, out);
        self.mask(j, out);
        softmax_in_place(out);
    }

    /// z(phi, .) from the mixed parameters: the one place that reads the layout of theta.
    fn logits_of_vector(&self, mixed: &[f64], phi: &[f64], z: &mut [f64]) {
        match self.per_action {
            true => action_logits(mixed, phi, z),
            false => phi_logits(mixed, phi, z),
        }
    }

    /// Invalid actions of agent j get the logit -inf (probability 0).
    fn mask(&self, j: usize, logits: &mut [f64]) {
        if let Some(v) = &self.valid {
            for (z, &ok) in logits.iter_mut().zip(&v[j]) {
                if !ok {
                    *z = f64::NEG_INFINITY;
                }
            }
        }
    }

    /// The chain rule through the logits: `out` (d = F |A|) += sum_s phi_j(s) dz[s, .], for
    /// dz = dJ/dz_j laid out [s * |A| + a] (the table's layout): dJ/d(mixed theta of j).
    /// With action features `out` (d = P) += sum_s sum_a dz[s, a] phi_j(s, a).
    pub fn add_pull_back(&self, j: usize, dz: &[f64], scale: f64, out: &mut [f64]) {
        let na = self.n_actions;
        if self.per_action {
            let p = self.dim();
            for (s, dzs) in dz.chunks(na).enumerate() {
                let phi = self.features.row(j, s).expect("a matrix map");
                for (block, &d) in phi.chunks(p).zip(dzs) {
                    if d != 0.0 {
                        add_scaled(out, scale * d, block);
                    }
                }
            }
            return;
        }
        if self.features.is_one_hot() {
            for (o, d) in out.iter_mut().zip(dz) {
                *o += scale * d;
            }
            return;
        }
        for (s, dzs) in dz.chunks(na).enumerate() {
            let phi = self.features.row(j, s).expect("a matrix map");
            for (f, &x) in phi.iter().enumerate() {
                if x != 0.0 {
                    for (o, d) in out[f * na..(f + 1) * na].iter_mut().zip(dzs) {
                        *o += scale * x * d;
                    }
                }
            }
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

    /// z_j(s, .) = phi^T (w_self theta_j + c sum_m theta_m) for phi = phi_j(s): the mixed
    /// parameters of each non-zero feature's row, each coordinate computed as `logits_into`
    /// computes it (so `probs` and `table_into` give the same bits), then `add_scaled`.
    fn feature_logits<R: Rows + ?Sized>(&self, j: usize, theta: &R, phi: &[f64], z: &mut [f64]) {
        let na = self.n_actions;
        let others = &self.others[j];
        // The rows looked up once, not once per feature (a lookup is a search in a held
        // table); on the stack for up to 32 coupled neighbours.
        let mut stack: [&[f64]; 32] = [&[]; 32];
        if others.is_empty() || others.len() > stack.len() || na > 16 {
            let mut row = vec![0.0; na];
            z.fill(0.0);
            for (f, &x) in phi.iter().enumerate() {
                if x != 0.0 {
                    self.logits_into(j, theta, f * na..(f + 1) * na, &mut row);
                    add_scaled(z, x, &row);
                }
            }
            return;
        }
        for (slot, &m) in stack.iter_mut().zip(others) {
            *slot = theta.row(m);
        }
        let rows = &stack[..others.len()];
        let own = theta.row(j);
        let c_other = (1.0 - self.w_self) / others.len() as f64;
        let mut mixed = [0.0; 16];
        let mixed = &mut mixed[..na];
        z.fill(0.0);
        for (f, &x) in phi.iter().enumerate() {
            if x != 0.0 {
                let range = f * na..(f + 1) * na;
                mixed.fill(0.0);
                for r in rows {
                    for (acc, t) in mixed.iter_mut().zip(&r[range.clone()]) {
                        *acc += t;
                    }
                }
                for (m, o) in mixed.iter_mut().zip(&own[range]) {
                    *m = self.w_self * o + c_other * *m;
                }
                add_scaled(z, x, mixed);
            }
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
        let na = self.n_actions;
        if self.per_action {
            let phi = self.features.row(j, s).expect("action features are a map");
            let p = self.dim();
            for (b, block) in phi.chunks(p).enumerate() {
                let weight = if b == a { 1.0 } else { 0.0 } - probs_s[b];
                if weight != 0.0 {
                    add_scaled(grad, c * weight, block);
                }
            }
            return;
        }
        let Some(phi) = self.features.row(j, s) else {
            let row = &mut grad[s * na..(s + 1) * na];
            for (b, g) in row.iter_mut().enumerate() {
                let indicator = if b == a { 1.0 } else { 0.0 };
                *g += c * (indicator - probs_s[b]);
            }
            return;
        };
        for (f, &x) in phi.iter().enumerate() {
            if x == 0.0 {
                continue;
            }
            let row = &mut grad[f * na..(f + 1) * na];
            for (b, g) in row.iter_mut().enumerate() {
                let indicator = if b == a { 1.0 } else { 0.0 };
                *g += c * x * (indicator - probs_s[b]);
            }
        }
    }
}

/// z = phi^T mixed, over the non-zero features in the order of f.
fn phi_logits(mixed: &[f64], phi: &[f64], z: &mut [f64]) {
    let na = z.len();
    z.fill(0.0);
    for (f, &x) in phi.iter().enumerate() {
        if x != 0.0 {
            add_scaled(z, x, &mixed[f * na..(f + 1) * na]);
        }
    }
}

/// z[a] = phi(a)^T mixed for the per-action blocks phi(a) = phi[a P .. (a + 1) P], P = |mixed|.
fn action_logits(mixed: &[f64], phi: &[f64], z: &mut [f64]) {
    for (za, block) in z.iter_mut().zip(phi.chunks(mixed.len())) {
        *za = block.iter().zip(mixed).map(|(x, m)| x * m).sum();
    }
}

/// z += x row: the one sum over features of the logits (in the order of f).
fn add_scaled(z: &mut [f64], x: f64, row: &[f64]) {
    for (acc, m) in z.iter_mut().zip(row) {
        *acc += x * m;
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

    /// grad_{theta_k} log pi_j(a | s) against central finite differences (1e-8), for every
    /// agent k of the 4 and every coordinate.
    fn assert_grad_matches_fd(
        pol: &CoupledSoftmax,
        theta: &Params,
        (j, s, a): (usize, usize, usize),
    ) {
        let na = pol.n_actions();
        let logp = |th: &Params| {
            let mut p = vec![0.0; na];
            pol.probs(j, s, th, &mut p);
            p[a].ln()
        };
        let mut probs = vec![0.0; na];
        pol.probs(j, s, theta, &mut probs);
        for k in 0..theta.n() {
            let mut grad = vec![0.0; pol.dim()];
            pol.add_grad_log_pi(j, k, s, a, &probs, 1.0, &mut grad);
            for (x, g) in grad.iter().enumerate() {
                let h = 1e-6;
                let mut tp = theta.clone();
                tp.row_mut(k)[x] += h;
                let mut tm = theta.clone();
                tm.row_mut(k)[x] -= h;
                let fd = (logp(&tp) - logp(&tm)) / (2.0 * h);
                assert!((fd - g).abs() < 1e-8, "j={j} k={k} x={x}: fd {fd} vs {g}");
            }
        }
    }

    /// A fixed theta with entries in [-1.25, 1.25].
    fn spread_theta(n: usize, d: usize) -> Params {
        let mut theta = Params::zeros(n, d);
        for (k, v) in theta.as_mut_slice().iter_mut().enumerate() {
            *v = ((k * 37 % 11) as f64 - 5.0) / 4.0;
        }
        theta
    }

    #[test]
    fn grad_log_pi_matches_finite_differences() {
        let g = Graph::line(4).unwrap();
        let pol = CoupledSoftmax::new(&g, 2, 0.9, 2, 3);
        assert_grad_matches_fd(&pol, &spread_theta(4, 6), (1, 1, 2));
        // Agent 3 is 2 hops from 1: coupled; kappa_p = 2 reaches it.
        assert!(pol.coupling(1, 3) > 0.0);
        assert_eq!(pol.coupling(0, 3), 0.0);
    }

    /// grad log pi over features and with a mask, against central finite differences, for
    /// every agent k of the coupling; an identity feature matrix gives the table's policy.
    #[test]
    fn feature_grad_log_pi_matches_finite_differences() {
        let g = Graph::line(4).unwrap();
        let (ns, f, na) = (3, 2, 3);
        let phi = |s: usize| vec![1.0, 0.5 * s as f64 - 0.3];
        let features = FeatureMap::shared(4, ns, f, phi);
        let mut mask = vec![vec![true; na]; 4];
        mask[1][0] = false;
        let pol = CoupledSoftmax::new(&g, 2, 0.7, ns, na)
            .with_features(features)
            .with_valid_actions(mask);
        assert_eq!((pol.dim(), pol.table_len()), (f * na, ns * na));
        let theta = spread_theta(4, f * na);
        for (j, s, a) in [(1, 2, 2), (0, 1, 0), (3, 0, 1)] {
            let mut probs = [0.0; 3];
            pol.probs(j, s, &theta, &mut probs);
            if j == 1 {
                assert_eq!(probs[0], 0.0, "a masked action has probability 0");
            }
            let table = pol.table(j, &theta);
            assert_eq!(
                &table[s * na..(s + 1) * na],
                &probs[..],
                "table and probs agree"
            );
            assert_grad_matches_fd(&pol, &theta, (j, s, a));
        }
        // The identity matrix is the one-hot map: the same policy as the table.
        let eye: Vec<Vec<f64>> = (0..ns)
            .map(|s| (0..ns).map(|t| (s == t) as u8 as f64).collect())
            .collect();
        let tab = CoupledSoftmax::new(&g, 1, 0.6, ns, na);
        let lin = tab
            .clone()
            .with_features(FeatureMap::from_matrices(4, ns, &[eye]).unwrap());
        let theta = Params::uniform(
            4,
            ns * na,
            1.0,
            &mut crate::model::rng::stream(1, crate::model::rng::Who::Graph, 0),
        );
        for j in 0..4 {
            for (x, y) in tab.table(j, &theta).iter().zip(lin.table(j, &theta)) {
                assert!((x - y).abs() < 1e-15, "{x} vs {y}");
            }
        }
    }

    /// Action-dependent features: grad log pi against central finite differences (coupled,
    /// masked), and the logits are phi(s, a)^T theta (checked on a point by hand).
    #[test]
    fn action_feature_grad_log_pi_matches_finite_differences() {
        let g = Graph::line(4).unwrap();
        let (ns, p, na) = (3, 2, 3);
        let phi = |s: usize| {
            (0..na * p)
                .map(|x| ((x * 7 + s * 3) % 5) as f64 / 4.0 - 0.4)
                .collect()
        };
        let features = FeatureMap::shared(4, ns, p * na, phi);
        let mut mask = vec![vec![true; na]; 4];
        mask[2][1] = false;
        let pol = CoupledSoftmax::new(&g, 1, 0.8, ns, na)
            .with_features(features.clone())
            .with_valid_actions(mask)
            .with_action_features()
            .unwrap();
        assert_eq!(pol.dim(), p);
        let theta = spread_theta(4, p);
        for (j, s, a) in [(1, 2, 2), (2, 1, 0), (0, 0, 1)] {
            assert_grad_matches_fd(&pol, &theta, (j, s, a));
        }
        // Agent 0 (one neighbour, 1): mixed = 0.8 theta_0 + 0.2 theta_1, z_a = phi(s, a) . mixed.
        let mixed: Vec<f64> = (0..p)
            .map(|f| 0.8 * theta.row(0)[f] + 0.2 * theta.row(1)[f])
            .collect();
        let row = phi(1);
        let z: Vec<f64> = (0..na)
            .map(|a| (0..p).map(|f| row[a * p + f] * mixed[f]).sum())
            .collect();
        let mut probs = [0.0; 3];
        pol.probs(0, 1, &theta, &mut probs);
        let norm: f64 = z.iter().map(|x| x.exp()).sum();
        for a in 0..na {
            assert!((probs[a] - z[a].exp() / norm).abs() < 1e-14);
        }
        let err = CoupledSoftmax::new(&g, 1, 0.8, ns, 2)
            .with_features(FeatureMap::shared(4, ns, 3, |_| vec![1.0; 3]))
            .with_action_features()
            .unwrap_err();
        assert!(err.contains("multiple of |A| = 2"), "{err}");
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
