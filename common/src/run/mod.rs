//! Running: the in-process runner (`sim`: every core of a run over a simulated network),
//! metrics of a run (`metrics`), the JSON records of its folder (`record`), the methods DSCP is compared with (`baselines`: DPG, SAC,
//! exact ascent) and the command-line flags the binaries share (`cli`). Imports from every
//! layer below.

pub mod baselines;
#[cfg(feature = "cli")]
pub mod cli;
pub mod metrics;
pub mod record;
pub mod sim;
