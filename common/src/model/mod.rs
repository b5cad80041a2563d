//! The problem: who the agents are and how they are joined (`graph`, `placement`), what they
//! face (`env`: factored environments), how they act (`policy`: the coupled softmax over
//! parameter tables, `params`), and the keyed random streams every draw comes from (`rng`).
//! Imports nothing of `common` outside this folder.

pub mod env;
pub mod f64_bytes;
pub mod features;
pub mod graph;
pub mod params;
pub mod placement;
pub mod policy;
pub(crate) mod prefetch;
pub mod problem;
pub mod rng;
