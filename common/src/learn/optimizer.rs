//! The local update of theta_i from agent i's own gradient estimate g_i (scenario field
//! `optimizer`). The paper's is eq. (19), theta_i <- theta_i + eta_t g_i (`sgd`, the
//! default). Beyond the paper, opt-in: Adam and RMSprop, each a per-agent computation on g_i
//! alone (its moments are agent i's own, kept in its checkpoint; no global state), so the
//! algorithm stays as distributed as the paper's. They rescale each coordinate of g_i by a
//! running estimate of its size; with an unbiased g_i the update direction is no longer an
//! unbiased gradient step, which is why they are measured (docs/REPRODUCTION.md), not assumed.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Optimizer {
    /// eq. (19): theta <- theta + eta_t g.
    #[default]
    Sgd,
    /// Adam (Kingma and Ba 2015) ascending: m <- b1 m + (1 - b1) g, v <- b2 v + (1 - b2) g^2,
    /// theta <- theta + eta_t m-hat / (sqrt(v-hat) + epsilon), with the bias corrections
    /// m-hat = m / (1 - b1^k), v-hat = v / (1 - b2^k) after k updates.
    Adam {
        beta1: f64,
        beta2: f64,
        epsilon: f64,
    },
    /// RMSprop: v <- beta v + (1 - beta) g^2, theta <- theta + eta_t g / (sqrt(v) + epsilon).
    RmsProp { beta: f64, epsilon: f64 },
}

impl Optimizer {
    /// Adam with the usual constants (beta1 0.9, beta2 0.999, epsilon 1e-8).
    pub fn adam() -> Optimizer {
        Optimizer::Adam {
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
        }
    }

    /// Why a field is invalid: (field, reason).
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        let unit = |x: f64| x.is_finite() && (0.0..1.0).contains(&x);
        let pos = |x: f64| x.is_finite() && x > 0.0;
        match *self {
            Optimizer::Sgd => None,
            Optimizer::Adam { beta1, .. } if !unit(beta1) => {
                Some(("optimizer.beta1", format!("must be in [0, 1), got {beta1}")))
            }
            Optimizer::Adam { beta2, .. } if !unit(beta2) => {
                Some(("optimizer.beta2", format!("must be in [0, 1), got {beta2}")))
            }
            Optimizer::RmsProp { beta, .. } if !unit(beta) => {
                Some(("optimizer.beta", format!("must be in [0, 1), got {beta}")))
            }
            Optimizer::Adam { epsilon, .. } | Optimizer::RmsProp { epsilon, .. }
                if !pos(epsilon) =>
            {
                Some((
                    "optimizer.epsilon",
                    format!("must be positive and finite, got {epsilon}"),
                ))
            }
            _ => None,
        }
    }
}

/// Agent i's optimizer moments (empty with `sgd` and before the first update): `m` the first
/// (Adam), `v` the second (Adam, RMSprop), `updates` how many were made.
#[derive(Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimizerState {
    #[serde(default)]
    pub updates: u64,
    #[serde(
        default,
        skip_serializing_if = "Vec::is_empty",
        with = "crate::model::f64_bytes"
    )]
    pub m: Vec<f64>,
    #[serde(
        default,
        skip_serializing_if = "Vec::is_empty",
        with = "crate::model::f64_bytes"
    )]
    pub v: Vec<f64>,
}

/// (`clone_from` reuses the arrays: an agent host checkpoints every agent each iteration.)
impl Clone for OptimizerState {
    fn clone(&self) -> Self {
        let mut c = OptimizerState::default();
        c.clone_from(self);
        c
    }

    fn clone_from(&mut self, source: &Self) {
        let OptimizerState { updates, m, v } = self;
        *updates = source.updates;
        m.clone_from(&source.m);
        v.clone_from(&source.v);
    }
}

impl OptimizerState {
    pub fn is_empty(&self) -> bool {
        self.updates == 0 && self.m.is_empty() && self.v.is_empty()
    }

    /// Checks a restored state against the optimizer and the dimension d, naming the field
    /// `at`.
    pub fn check(&self, kind: Optimizer, d: usize, at: &str) -> Result<(), String> {
        let (m, v) = match kind {
            Optimizer::Sgd => (0, 0),
            Optimizer::Adam { .. } => (d, d),
            Optimizer::RmsProp { .. } => (0, d),
        };
        let fresh = self.is_empty();
        if !fresh && (self.m.len() != m || self.v.len() != v) {
            return Err(format!(
                "field `{at}`: expected {m} first and {v} second moments for optimizer {kind:?}, got {} and {}",
                self.m.len(),
                self.v.len()
            ));
        }
        if self.m.iter().chain(&self.v).any(|x| !x.is_finite()) {
            return Err(format!("field `{at}`: a moment is not finite"));
        }
        if self.v.iter().any(|x| *x < 0.0) {
            return Err(format!("field `{at}`: a second moment is negative"));
        }
        Ok(())
    }

    /// The change of theta_i for gradient `g` and step eta: eta g with `sgd` (eq. 19), the
    /// rescaled step otherwise; the moments learn from g.
    pub fn step(&mut self, kind: Optimizer, g: &[f64], eta: f64, change: &mut [f64]) {
        if kind == Optimizer::Sgd {
            // Nothing to keep: the paper's checkpoint has no moments.
            for (c, gr) in change.iter_mut().zip(g) {
                *c = eta * gr;
            }
            return;
        }
        self.updates += 1;
        match kind {
            Optimizer::Sgd => unreachable!("handled above"),
            Optimizer::Adam {
                beta1,
                beta2,
                epsilon,
            } => {
                self.m.resize(g.len(), 0.0);
                self.v.resize(g.len(), 0.0);
                let k = self.updates as i32;
                let (c1, c2) = (1.0 - beta1.powi(k), 1.0 - beta2.powi(k));
                for (((c, gr), m), v) in change.iter_mut().zip(g).zip(&mut self.m).zip(&mut self.v)
                {
                    *m = beta1 * *m + (1.0 - beta1) * gr;
                    *v = beta2 * *v + (1.0 - beta2) * gr * gr;
                    *c = eta * (*m / c1) / ((*v / c2).sqrt() + epsilon);
                }
            }
            Optimizer::RmsProp { beta, epsilon } => {
                self.v.resize(g.len(), 0.0);
                for ((c, gr), v) in change.iter_mut().zip(g).zip(&mut self.v) {
                    *v = beta * *v + (1.0 - beta) * gr * gr;
                    *c = eta * gr / (v.sqrt() + epsilon);
                }
            }
        }
    }
}
