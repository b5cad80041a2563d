//! Every integration and statistical test of the workspace, in one test binary: one link
//! instead of 28 (the modules that open Zenoh sessions instantiate its generics once), and
//! one process whose two test threads keep both cores busy, an in-process test beside the
//! deployment of the moment (deployments take `dscp_tests::deploy::serial()`, one at a time).

mod access_control;
mod agent_files;
mod bad_input;
mod baselines;
mod boundary_resend;
mod core_wiring;
mod corpus_fuzz;
mod crash;
mod critic;
mod deployment;
mod determinism;
mod env_rules;
mod eviction;
mod exact;
mod faults;
mod fuzz;
mod host_membership;
mod hosts;
mod initial_theta;
mod join;
mod launcher;
mod layers;
mod local_push_sum;
mod membership;
mod membership_deployment;
mod moves;
mod multihost;
mod net_units;
mod observed;
mod policy_eval;
mod pushsum;
mod served;
mod sumo;
mod tabular;
mod tls;
mod unbiasedness;
mod validation;
