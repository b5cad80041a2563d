//! Step-size schedules eta_{theta,t} (eq. 18; Assumption 5 asks for O(1/t)).

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StepSize {
    /// eta_t = value.
    Constant { value: f64 },
    /// eta_t = a / (b + t), t = 1, 2, ...: the O(1/t) schedule of Assumption 5.
    Harmonic { a: f64, b: f64 },
}

impl StepSize {
    /// eta_{theta,t} for iteration t >= 1.
    pub fn at(&self, t: u64) -> f64 {
        match *self {
            StepSize::Constant { value } => value,
            StepSize::Harmonic { a, b } => a / (b + t as f64),
        }
    }
}

/// A baseline b_i subtracted from Q-hat in eq. (18) (beyond the paper). b_i depends only on
/// past iterations, never on the current sample, so the estimate stays unbiased while its
/// variance drops (Q-hat on path planning is a large negative number of one sign).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum QBaseline {
    /// The paper's estimator.
    #[default]
    None,
    /// b_i <- b_i + rate (Q-hat_i - b_i) after each iteration (b_i = 0 at the start).
    RunningMean { rate: f64 },
}
