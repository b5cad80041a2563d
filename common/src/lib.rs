//! dscp-common: the algorithm core of DSCP (Distributed Scalable Coupled Policy), sans IO.
//!
//! Nothing here touches a clock, a socket, a thread or a global RNG: the agent and
//! environment cores are deterministic state machines driven by explicit inputs, so the
//! in-process runner (`sim`) and the networked processes run the same code and, for the same
//! scenario and seed, end with bit-identical parameters.
//!
//! Where the paper lives: eq. (10) push-sum mixing, eq. (16)-(19) the update, eq. (20) the
//! push-sum correction in [`agent`]; eq. (16)-(18) as pure functions in [`estimator`]; the
//! coupled softmax (Section VI-B) in [`policy`]; the environments (Section VI-A, Remark 1) in
//! [`env`]; the exact J(theta) and gradient (scenarios.md section 5) in [`exact`].

#![deny(unsafe_code)]

pub mod agent;
pub mod baselines;
#[cfg(feature = "cli")]
pub mod cli;
pub mod env;
pub mod env_core;
pub mod estimates;
pub mod estimator;
pub mod exact;
pub mod f64_bytes;
pub mod graph;
pub mod membership;
pub mod metrics;
pub mod optimizer;
pub mod params;
pub mod placement;
pub mod policy;
mod prefetch;
pub mod q_baseline;
pub mod rng;
pub mod scenario;
pub mod schedule;
pub mod served;
pub mod sim;
pub mod wire;
