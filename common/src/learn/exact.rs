//! The exact objective J(theta) and its gradient (scenarios.md section 5).
//!
//! Under theta, each agent's (s_i, a_i) process is its own Markov chain (its policy reads s_i
//! and fixed parameters; its transition reads (s_i, a_i)). So the marginals
//! x_{j,t}(s, a) = mu_{j,t}(s) pi_j(a | s) propagate exactly, and E[r_{i,t}] is a multilinear
//! function F_i of the marginals of i's reward scope:
//!   J(theta) = (1/N) sum_i sum_{t < H} gamma^t F_i(x_{N^kr_i, t}),  gamma^H <= 1e-12.
//! The gradient runs in reverse through each chain. With G_{j,t} = dJ/dx_{j,t} (a partial of a
//! multilinear form: E[r | z_j] under the other marginals), the backward pass
//!   Qv_t(s, a) = G_{j,t}(s, a) + sum_{s'} P_j(s' | s, a) V_{t+1}(s'),  V_t(s) = sum_a pi_j(a|s) Qv_t(s, a)
//! gives dJ/dz_j[s, a] = sum_t mu_{j,t}(s) pi_j(a | s) (Qv_t(s, a) - V_t(s)) for the logits z_j,
//! and dJ/dtheta_k = sum_j c_{jk} dJ/dz_j (the logits are linear in theta, see `policy`).

use crate::model::env::RewardForm;
use crate::model::params::Params;
use crate::model::problem::Problem;

/// Tables above this many entries are not precomputed; the reward is called per term.
const MAX_TABLE: usize = 1 << 22;

/// Per other member k of a scope: the non-zero pairwise terms (z_i, z_k, v).
type PairTerms = Vec<(usize, Vec<(usize, usize, f64)>)>;

pub struct Exact<'a> {
    problem: Problem<'a>,
    horizon: usize,
    /// Per agent: the reward table over its scope's local values (General and StatesOnly).
    tables: Vec<Option<Vec<f64>>>,
    /// Per agent, per other member k of the scope: non-zero pairwise terms (z_i, z_k, v).
    pairs: Vec<PairTerms>,
}

/// J(theta) and, if asked, grad J(theta) (row k = dJ/dtheta_k).
pub struct Evaluation {
    pub objective: f64,
    pub gradient: Option<Params>,
}

impl<'a> Exact<'a> {
    pub fn new(problem: Problem<'a>) -> Exact<'a> {
        let env = problem.env;
        let horizon = ((1e-12f64).ln() / problem.gamma.ln()).ceil() as usize;
        let n = env.n_agents();
        let (ns, na) = (env.n_states(), env.n_actions());
        let mut tables = vec![None; n];
        let mut pairs = vec![Vec::new(); n];
        match env.reward_form() {
            RewardForm::Pairwise => {
                for (i, list) in pairs.iter_mut().enumerate() {
                    for &k in env.reward_scope(i).iter().filter(|&&k| k != i) {
                        let mut terms = Vec::new();
                        for zi in 0..ns * na {
                            for zk in 0..ns * na {
                                let v = env.pairwise(i, k, (zi / na, zi % na), (zk / na, zk % na));
                                if v != 0.0 {
                                    terms.push((zi, zk, v));
                                }
                            }
                        }
                        list.push((k, terms));
                    }
                }
            }
            form => {
                let per = if form == RewardForm::StatesOnly {
                    ns
                } else {
                    ns * na
                };
                for (i, table) in tables.iter_mut().enumerate() {
                    let m = env.reward_scope(i).len();
                    let size = per.checked_pow(m as u32).filter(|&s| s <= MAX_TABLE);
                    *table = size.map(|size| {
                        let mut local = vec![(0, 0); m];
                        (0..size)
                            .map(|idx| {
                                decode(idx, per, na, &mut local, form);
                                env.reward(i, &local)
                            })
                            .collect()
                    });
                }
            }
        }
        Exact {
            problem,
            horizon,
            tables,
            pairs,
        }
    }

    /// The truncation horizon H (gamma^H <= 1e-12).
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn objective(&self, theta: &Params) -> f64 {
        self.evaluate(theta, false).objective
    }

    // Indices name agents, states and actions as in the formulas; iterators would hide them.
    #[allow(clippy::needless_range_loop)]
    pub fn evaluate(&self, theta: &Params, with_gradient: bool) -> Evaluation {
        let s = self.problem;
        let env = s.env;
        let (n, ns, na) = (env.n_agents(), env.n_states(), env.n_actions());
        let sa = ns * na;
        let h = self.horizon;
        let pis: Vec<Vec<f64>> = (0..n).map(|j| s.policy.table(j, theta)).collect();
        // Forward: x[j][t * sa + z], z = s * na + a.
        let mut x = vec![vec![0.0; h * sa]; n];
        let mut mus = vec![vec![0.0; h * ns]; n];
        for j in 0..n {
            let mut mu = vec![0.0; ns];
            for &(s0, p) in env.initial(j) {
                mu[s0] += p;
            }
            for t in 0..h {
                mus[j][t * ns..(t + 1) * ns].copy_from_slice(&mu);
                let xt = &mut x[j][t * sa..(t + 1) * sa];
                let mut next = vec![0.0; ns];
                for st in 0..ns {
                    if mu[st] == 0.0 {
                        continue;
                    }
                    for a in 0..na {
                        let w = mu[st] * pis[j][st * na + a];
                        xt[st * na + a] = w;
                        for &(s2, p) in env.transition(j, st, a) {
                            next[s2] += w * p;
                        }
                    }
                }
                mu = next;
            }
        }
        // Expected rewards, and their partials G[j][t * sa + z] (already weighted gamma^t / N).
        let mut grads = with_gradient.then(|| vec![vec![0.0; h * sa]; n]);
        let mut objective = 0.0;
        // J is the members' average (all N without membership changes): ids that are not
        // members of the epoch are isolated and their rewards are nobody's.
        let mut disc = 1.0 / s.n_members() as f64;
        let form = env.reward_form();
        for t in 0..h {
            let mut step = 0.0;
            for &i in s.members {
                let scope = env.reward_scope(i);
                let slice = |j: usize| &x[j][t * sa..(t + 1) * sa];
                let value = match form {
                    RewardForm::Pairwise => {
                        let xi = slice(i);
                        let mut v = 0.0;
                        let mut own_partial = vec![0.0; sa];
                        for (z, &p) in xi.iter().enumerate() {
                            if p != 0.0 {
                                let u = env.unary(i, (z / na, z % na));
                                v += p * u;
                                own_partial[z] += u;
                            }
                        }
                        for (k, terms) in &self.pairs[i] {
                            let xk = slice(*k);
                            for &(zi, zk, val) in terms {
                                let (pi_, pk) = (xi[zi], xk[zk]);
                                if pi_ == 0.0 && pk == 0.0 {
                                    continue;
                                }
                                v += pi_ * pk * val;
                                own_partial[zi] += pk * val;
                                if let Some(g) = grads.as_mut() {
                                    g[*k][t * sa + zk] += disc * pi_ * val;
                                }
                            }
                        }
                        if let Some(g) = grads.as_mut() {
                            for (z, op) in own_partial.iter().enumerate() {
                                g[i][t * sa + z] += disc * op;
                            }
                        }
                        v
                    }
                    RewardForm::StatesOnly | RewardForm::General => {
                        let per = if form == RewardForm::StatesOnly {
                            ns
                        } else {
                            sa
                        };
                        let margs: Vec<Vec<f64>> = scope
                            .iter()
                            .map(|&j| {
                                if per == ns {
                                    mus[j][t * ns..(t + 1) * ns].to_vec()
                                } else {
                                    slice(j).to_vec()
                                }
                            })
                            .collect();
                        let mut partials =
                            grads.as_ref().map(|_| vec![vec![0.0; per]; scope.len()]);
                        let v = self.expect_general(i, &margs, per, partials.as_mut());
                        if let (Some(g), Some(parts)) = (grads.as_mut(), partials) {
                            for (m, &j) in scope.iter().enumerate() {
                                for z in 0..sa {
                                    let zz = if per == ns { z / na } else { z };
                                    g[j][t * sa + z] += disc * parts[m][zz];
                                }
                            }
                        }
                        v
                    }
                };
                step += value;
            }
            objective += disc * step;
            disc *= s.gamma;
        }
        let gradient = grads.map(|g| {
            // Backward through each chain: dJ/dz_j.
            let mut dz = Params::zeros(n, sa);
            for j in 0..n {
                let mut v_next = vec![0.0; ns];
                let row = dz.row_mut(j);
                for t in (0..h).rev() {
                    let mut v = vec![0.0; ns];
                    let mut qv = vec![0.0; sa];
                    for st in 0..ns {
                        for a in 0..na {
                            let z = st * na + a;
                            let mut q = g[j][t * sa + z];
                            for &(s2, p) in env.transition(j, st, a) {
                                q += p * v_next[s2];
                            }
                            qv[z] = q;
                            v[st] += pis[j][z] * q;
                        }
                    }
                    for st in 0..ns {
                        let mu = mus[j][t * ns + st];
                        if mu == 0.0 {
                            continue;
                        }
                        for a in 0..na {
                            let z = st * na + a;
                            row[z] += mu * pis[j][z] * (qv[z] - v[st]);
                        }
                    }
                    v_next = v;
                }
            }
            // Chain rule through the linear logits: dJ/dtheta_k = sum_j c_{jk} dJ/dz_j, with
            // dJ/dz_j pulled back through phi_j (the identity for a table).
            let mut out = Params::zeros(n, s.policy.dim());
            for k in 0..n {
                for j in s.graph.k_hop(k, s.kappa_p) {
                    let c = s.policy.coupling(j, k);
                    if c != 0.0 {
                        s.policy.add_pull_back(j, dz.row(j), c, out.row_mut(k));
                    }
                }
            }
            out
        });
        Evaluation {
            objective,
            gradient,
        }
    }

    /// E[r_i] = sum over the product of the scope's marginals (`per` values each), with the
    /// partials d E / d marg_m(z) if asked.
    fn expect_general(
        &self,
        i: usize,
        margs: &[Vec<f64>],
        per: usize,
        mut partials: Option<&mut Vec<Vec<f64>>>,
    ) -> f64 {
        let env = self.problem.env;
        let form = env.reward_form();
        let m = margs.len();
        let supports: Vec<Vec<usize>> = margs
            .iter()
            .map(|mg| (0..per).filter(|&z| mg[z] != 0.0).collect())
            .collect();
        if supports.iter().any(|s| s.is_empty()) {
            return 0.0;
        }
        let mut pos = vec![0usize; m];
        let mut zs: Vec<usize> = supports.iter().map(|s| s[0]).collect();
        let mut local = vec![(0, 0); m];
        let mut total = 0.0;
        let mut prefix = vec![1.0; m + 1];
        let mut suffix = vec![1.0; m + 1];
        let na = env.n_actions();
        loop {
            for k in 0..m {
                prefix[k + 1] = prefix[k] * margs[k][zs[k]];
            }
            let r = match &self.tables[i] {
                Some(table) => table[zs.iter().fold(0, |acc, &z| acc * per + z)],
                None => {
                    for k in 0..m {
                        local[k] = if form == RewardForm::StatesOnly {
                            (zs[k], 0)
                        } else {
                            (zs[k] / na, zs[k] % na)
                        };
                    }
                    env.reward(i, &local)
                }
            };
            total += prefix[m] * r;
            if let Some(parts) = partials.as_deref_mut() {
                for k in (0..m).rev() {
                    suffix[k] = suffix[k + 1] * margs[k][zs[k]];
                }
                for k in 0..m {
                    parts[k][zs[k]] += prefix[k] * suffix[k + 1] * r;
                }
            }
            // Odometer over the supports.
            let mut k = m;
            loop {
                if k == 0 {
                    return total;
                }
                k -= 1;
                pos[k] += 1;
                if pos[k] < supports[k].len() {
                    zs[k] = supports[k][pos[k]];
                    break;
                }
                pos[k] = 0;
                zs[k] = supports[k][0];
            }
        }
    }
}

/// Mixed-radix decoding of a table index into local pairs (most significant first).
fn decode(mut idx: usize, per: usize, na: usize, local: &mut [(usize, usize)], form: RewardForm) {
    for slot in local.iter_mut().rev() {
        let z = idx % per;
        idx /= per;
        *slot = if form == RewardForm::StatesOnly {
            (z, 0)
        } else {
            (z / na, z % na)
        };
    }
}

/// Convenience: the exact objective with a freshly built evaluator.
pub fn objective(problem: Problem, theta: &Params) -> f64 {
    Exact::new(problem).objective(theta)
}
