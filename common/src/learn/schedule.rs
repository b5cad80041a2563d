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
