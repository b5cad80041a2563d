//! `env-server`: owns the transition model and the rewards, runs the episodes of Algorithm 1
//! in lockstep with all agents (driving `common::protocol::env_core::EnvCore`), and sends each agent only
//! its own state and reward. By default it holds the Zenoh router (tcp/127.0.0.1:7447), so a
//! local run needs nothing else; `--listen/--connect/--config` join any other deployment.
//!
//! It also runs the join barrier (every agent's liveliness token, with the right scenario
//! hash, once each), the end of the run (every agent's final status, then `stop`, then it
//! waits for the agents to leave), and, opt-in, the evaluation telemetry (`--monitor-every`):
//! exact J(theta_t), ||grad J(theta_t)|| and the estimation error into `<out>/metrics.csv`.
//!
//! Crash safety: at every episode boundary it writes its state atomically to `--state`
//! (default `<out>/state/env-server.json`) before the episode's last observations leave.
//! Restarted with the same arguments it resumes from there (the episode in flight is replayed
//! from the agents' resent actions and the keyed random streams). An agent that leaves may
//! come back within `--patience` seconds; lost messages are asked for again (`resend/env`)
//! after `--resend-after` seconds without progress.
//!
//! Files: `session.rs` (the session loop; its start, episode boundaries and inputs in
//! `session/`), `barrier.rs` (the join barrier and liveliness),
//! `server.rs` (what the session holds and how it talks), `decide.rs` (membership decisions:
//! eviction, the boundary to redo from), `state.rs` (the checkpoint),
//! `monitor.rs` (telemetry and metrics.csv).

mod barrier;
mod decide;
mod monitor;
mod server;
mod session;
mod state;

use server::{Server, MAX_NEW_IDS};
use session::run;
use state::EnvState;

use clap::Parser;
use common::model::rng::Who;
use common::protocol::agent::DropKind;
use common::protocol::env_core::{EnvCheckpoint, EnvCore, EnvInput, EnvOutput};
use common::protocol::epochs::EpochSetups;
use common::protocol::membership::{is_current, Decision};
use common::protocol::scenario::{EnvFactory, Setup};
use common::protocol::served::check_info;
use common::protocol::wire::{
    ActBatch, Action, Control, ControlKind, Monitor, ObsBatch, Observation, Resend, Status, Want,
};
use net::codec::{agent_name, decode_gen, host_name};
use net::keys::Member;
use net::session::{Inbox, Incoming, Outbox};
use net::{Keys, RunArgs};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::sample::SampleKind;

#[derive(Parser)]
#[command(name = "env-server", about = "The DSCP environment server (Zenoh)")]
pub struct Args {
    #[command(flatten)]
    common: RunArgs,
    /// Results folder (default results/<run>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Ask agents for telemetry every this many iterations and evaluate it exactly (0: off).
    /// The telemetry reveals every agent's parameters to this process.
    #[arg(long, default_value_t = 100)]
    monitor_every: u64,
    /// Write theta of every monitor point (and of iteration 0) to <out>/policy_eval/theta-<t>.json,
    /// the snapshots `dscp policy-eval RUN` judges (as `dscp run --policy-eval` does in process).
    #[arg(long)]
    theta_snapshots: bool,
    /// Seconds to wait for all agents (and watchers) to join.
    #[arg(long, default_value_t = 60.0)]
    join_timeout: f64,
    #[command(flatten)]
    recovery: net::state::RecoveryArgs,
    /// Remove an agent whose process has been gone (its liveliness token) for this many
    /// seconds, instead of waiting --patience for it and aborting: the iteration in flight is
    /// redone without it from a boundary every other agent holds, and the decision is written
    /// to membership.jsonl (`dscp run --membership` replays it). Off by default.
    #[arg(long)]
    evict_after: Option<f64>,
    /// With a served model (`"kind": "served"`): seconds to wait for each answer of the model
    /// (it has the join timeout to appear at the start).
    #[arg(long, default_value_t = 10.0)]
    model_timeout: f64,
    /// Also wait for this many `dscp-watch` recorders before starting.
    #[arg(long, default_value_t = 0)]
    expect_watchers: usize,
    /// Checkpoint (default file <out>/state/env-server.json).
    #[command(flatten)]
    state: net::state::StateArgs,
}

const ACT: usize = 0;
const STATUS: usize = 1;
const MONITOR: usize = 2;
const ALIVE: usize = 3;
const RESEND: usize = 4;
const ACT_HOST: usize = 5;
const RESEND_HOST: usize = 6;

/// The whole `env-server` program: parses the command line and runs the env-server, with
/// `custom` building the environment of a `"kind": "custom"` scenario. The stock binary passes
/// `common::protocol::scenario::no_custom_env`; a crate with its own `FactoredEnv` passes its factory
/// (examples/traffic).
pub fn main_with(custom: EnvFactory) -> ExitCode {
    net::init_logging();
    net::run_program("env-server", run(Args::parse(), custom))
}
