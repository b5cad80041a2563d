//! dscp-common: the algorithm core of DSCP (Distributed Scalable Coupled Policy), sans IO.
//!
//! Nothing here touches a clock, a socket, a thread or a global RNG: the agent and
//! environment cores are deterministic state machines driven by explicit inputs, so the
//! in-process runner (`run::sim`) and the networked processes run the same code and, for the
//! same scenario and seed, end with bit-identical parameters.
//!
//! Four layers, each a folder that imports only from the folders below it (checked by
//! tests/tests/it/layers.rs):
//! - [`model`]: the problem: graph, factored environments, the coupled softmax policy,
//!   parameter tables, keyed random streams;
//! - [`learn`]: estimating and stepping: the gradient estimators (eq. 16-18), the baselines
//!   of Q-hat, the optimizers and step sizes, the exact J and gradient;
//! - [`protocol`]: what the processes of a run share: the scenario they agree on, the wire
//!   types, membership epochs, push-sum (eq. 10, 20), the model protocol of served
//!   environments, and the agent and environment cores;
//! - [`run`]: the in-process runner, metrics, the comparison baselines (DPG, SAC, exact
//!   ascent) and the shared command-line flags.
//!
//! Where the paper lives: eq. (10) push-sum mixing, eq. (16)-(19) the update, eq. (20) the
//! push-sum correction in [`protocol::agent`]; eq. (16)-(18) as pure functions in
//! [`learn::estimator`]; the coupled softmax (Section VI-B) in [`model::policy`]; the
//! environments (Section VI-A, Remark 1) in [`model::env`]; the exact J(theta) and gradient
//! (scenarios.md section 5) in [`learn::exact`].

#![deny(unsafe_code)]

pub mod learn;
pub mod model;
pub mod protocol;
pub mod run;
