//! Estimating and stepping: the geometric 2-horizon gradient estimator (eq. 16-18) and the
//! every-step sum (`estimator`), the baselines of Q-hat (`q_baseline`), the local update
//! (`optimizer`, `schedule`: eq. 19 and its variants), and the exact J(theta) and gradient
//! (`exact`). Imports only from `model`.

pub mod critic;
pub mod estimator;
pub mod exact;
pub mod optimizer;
pub mod q_baseline;
pub mod schedule;
