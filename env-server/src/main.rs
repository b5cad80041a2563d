//! `env-server`: owns the transition model and the rewards, runs the episodes of Algorithm 1
//! in lockstep with all agents (driving `common::env_core::EnvCore`), and sends each agent only
//! its own state and reward. By default it holds the Zenoh router (tcp/127.0.0.1:7447), so a
//! local run needs nothing else; `--listen/--connect/--config` join any other deployment.
//!
//! It also runs the join barrier (every agent's liveliness token, with the right scenario
//! hash, once each), the end of the run (every agent's final status), and, opt-in, the
//! evaluation telemetry (`--monitor-every`): exact J(theta_t), ||grad J(theta_t)|| and the
//! estimation error into `<out>/metrics.csv`.

mod monitor;

use clap::Parser;
use common::env_core::{EnvCore, EnvInput, EnvOutput};
use common::scenario::Setup;
use common::wire::{Action, Control, ControlKind, Monitor, Status};
use net::codec::{agent_name, decode};
use net::keys::Member;
use net::session::{Inbox, Incoming, Outbox};
use net::{Keys, RunArgs};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::sample::SampleKind;

#[derive(Parser)]
#[command(name = "env-server", about = "The DSCP environment server (Zenoh)")]
struct Args {
    #[command(flatten)]
    common: RunArgs,
    /// Results folder (default results/<run>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Ask agents for telemetry every this many iterations and evaluate it exactly (0: off).
    /// The telemetry reveals every agent's parameters to this process.
    #[arg(long, default_value_t = 100)]
    monitor_every: u64,
    /// Seconds to wait for all agents (and watchers) to join.
    #[arg(long, default_value_t = 60.0)]
    join_timeout: f64,
    /// Seconds any single wait of the run may take.
    #[arg(long, default_value_t = 30.0)]
    step_timeout: f64,
    /// Also wait for this many `dscp-watch` recorders before starting.
    #[arg(long, default_value_t = 0)]
    expect_watchers: usize,
}

const ACT: usize = 0;
const STATUS: usize = 1;
const MONITOR: usize = 2;
const ALIVE: usize = 3;

#[tokio::main(flavor = "multi_thread", worker_threads = 1)]
async fn main() -> ExitCode {
    net::init_logging();
    net::exit_code("env-server", run(Args::parse()).await)
}

struct Server {
    out: Outbox,
    keys: Keys,
    run: String,
    setup: Arc<Setup>,
    dropped: u64,
}

async fn run(args: Args) -> Result<(), String> {
    let setup = Arc::new(args.common.setup()?);
    let n = setup.n();
    let total = setup.spec.iterations;
    let keys = args.common.keys()?;
    let out_dir = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("results").join(&args.common.net.run));
    std::fs::create_dir_all(&out_dir)
        .map_err(|e| format!("cannot create {}: {e}", out_dir.display()))?;
    let config =
        args.common
            .net
            .zenoh_config(net::args::Mode::Router, &["tcp/127.0.0.1:7447"], &[])?;
    let join = Duration::from_secs_f64(args.join_timeout);
    let step = Duration::from_secs_f64(args.step_timeout);
    let session = net::session::open(config, Duration::from_secs(10)).await?;
    let mut inbox = Inbox::default();
    inbox.subscribe(&session, &keys.act_all(), ACT).await?;
    inbox
        .subscribe(&session, &keys.status_all(), STATUS)
        .await?;
    if args.monitor_every > 0 {
        inbox
            .subscribe(&session, &keys.monitor_all(), MONITOR)
            .await?;
    }
    inbox
        .watch_liveliness(&session, &keys.alive_all(), ALIVE)
        .await?;
    let nonce = net::process_nonce();
    let _token = session
        .liveliness()
        .declare_token(keys.alive_env(&setup.hash, &nonce))
        .await
        .map_err(|e| format!("cannot declare the liveliness token: {e}"))?;
    let mut server = Server {
        out: Outbox::new(session, &args.common.net.run, "env"),
        keys,
        run: args.common.net.run.clone(),
        setup: setup.clone(),
        dropped: 0,
    };
    println!("env-server: run `{}`, scenario {} (hash {}), N = {n}, {total} iterations; waiting for {n} agents", server.run, setup.spec.name, setup.hash);

    // The join barrier.
    let mut members: BTreeMap<usize, String> = BTreeMap::new();
    let mut watchers = 0usize;
    let deadline = Instant::now() + join;
    while members.len() < n || watchers < args.expect_watchers {
        let Some(m) = inbox.next_before(deadline).await else {
            let missing: Vec<usize> = (0..n).filter(|i| !members.contains_key(i)).collect();
            let e = format!(
                "agents {missing:?} did not join within {join:?} ({watchers}/{} watchers)",
                args.expect_watchers
            );
            return server.abort(e).await;
        };
        if m.source != ALIVE {
            continue; // nothing else is expected before the start
        }
        if m.kind == SampleKind::Delete {
            if let Ok(Member::Agent { id, nonce, .. }) = server.keys.member(&m.key) {
                if members.get(&id) == Some(&nonce) {
                    members.remove(&id);
                }
            }
            continue;
        }
        if m.key.contains("/alive/watch/") {
            watchers += 1;
            continue;
        }
        match server.keys.member(&m.key) {
            Ok(Member::Agent { id, hash, nonce }) => {
                if id >= n {
                    return server.abort(format!("a process claims agent {id}, but the scenario has {n} agents (ids 0..={})", n - 1)).await;
                }
                if hash != setup.hash {
                    return server.abort(format!("agent {id} runs scenario hash {hash}, the env-server {}: start every process with the same scenario and overrides", setup.hash)).await;
                }
                if let Some(other) = members.get(&id) {
                    if *other != nonce {
                        return server
                            .abort(format!(
                                "two processes claim agent {id} (nonces {other} and {nonce})"
                            ))
                            .await;
                    }
                }
                members.insert(id, nonce);
            }
            Ok(Member::Env { nonce: other, .. }) if other != nonce => {
                return server
                    .abort(format!(
                        "another env-server (nonce {other}) is in run `{}`",
                        server.run
                    ))
                    .await;
            }
            _ => {}
        }
    }
    let go = Control {
        kind: ControlKind::Go,
        scenario_hash: setup.hash.clone(),
        start: 1,
        iterations: total,
        monitor_every: args.monitor_every,
        reason: None,
    };
    server.control(&go).await?;
    println!("env-server: all {n} agents joined; starting");

    let mut monitor = monitor::Monitor::new(&setup, &out_dir, args.monitor_every, &args, total)?;
    let started = Instant::now();
    let mut env = EnvCore::new(setup.clone());
    let mut out = Vec::new();
    env.handle(EnvInput::Start(1), &mut out)?;
    let mut steps = env.horizons().map_or(0, |h| h.steps());
    let mut statuses: BTreeMap<usize, Status> = BTreeMap::new();
    let mut deadline = Instant::now() + step;
    let mut next_progress = (total / 10).max(1);
    loop {
        for o in std::mem::take(&mut out) {
            match o {
                EnvOutput::Observe { to, obs } => {
                    server.out.send(&server.keys.obs(to), &obs).await?
                }
                EnvOutput::Done(t) => {
                    if t >= next_progress || t == total {
                        println!(
                            "env-server: iteration {t}/{total} ({:.0} it/s){}",
                            t as f64 / started.elapsed().as_secs_f64(),
                            monitor.last_line()
                        );
                        next_progress = t + (total / 10).max(1);
                    }
                    if t < total {
                        env.handle(EnvInput::Start(t + 1), &mut out)?;
                        steps += env.horizons().map_or(0, |h| h.steps());
                    }
                }
                EnvOutput::Dropped { kind, reason } => {
                    server.note_drop(&format!("({kind:?}) {reason}"))
                }
            }
        }
        if !out.is_empty() {
            continue;
        }
        if statuses.len() == n && env.completed() == total && monitor.complete() {
            break;
        }
        let Some(m) = inbox.next_before(deadline).await else {
            let waiting = if env.completed() < total {
                env.waiting_for()
            } else if statuses.len() < n {
                format!(
                    "the final status of agents {:?}",
                    (0..n)
                        .filter(|i| !statuses.contains_key(i))
                        .collect::<Vec<_>>()
                )
            } else {
                monitor.waiting_for()
            };
            return server.abort(format!("waited {step:?} for {waiting}")).await;
        };
        deadline = Instant::now() + step;
        match m.source {
            ACT => {
                if let Some((from, action)) = server.decode_from_agent::<Action>(&m, "act") {
                    env.handle(EnvInput::Action { from, action }, &mut out)?;
                }
            }
            STATUS => {
                if let Some((from, s)) = server.decode_from_agent::<Status>(&m, "status") {
                    if s.iteration != total || s.theta.len() != setup.dim() {
                        server.note_drop(&format!(
                            "status of agent {from}: iteration {} / {} values",
                            s.iteration,
                            s.theta.len()
                        ));
                    } else {
                        statuses.insert(from, s);
                    }
                }
            }
            MONITOR => {
                if let Some((from, r)) = server.decode_from_agent::<Monitor>(&m, "monitor") {
                    if let Err(e) = monitor.add(from, r, started.elapsed().as_secs_f64()) {
                        server.note_drop(&e);
                    }
                }
            }
            ALIVE => {
                match (m.kind, server.keys.member(&m.key)) {
                    (SampleKind::Delete, Ok(Member::Agent { id, nonce, .. })) => {
                        if members.get(&id) == Some(&nonce) && statuses.len() < n {
                            let e = format!("agent {id} left the run at iteration {} (its liveliness token is gone)", env.completed() + 1);
                            return server.abort(e).await;
                        }
                    }
                    (SampleKind::Put, Ok(Member::Agent { id, hash, nonce }))
                        if members.get(&id) != Some(&nonce) =>
                    {
                        let e = if id >= n {
                            format!("a process claims agent {id}, but the scenario has {n} agents")
                        } else if hash != setup.hash {
                            format!("a process for agent {id} joined with scenario hash {hash}, the env-server runs {}", setup.hash)
                        } else {
                            format!("two processes claim agent {id} (a second one joined during the run)")
                        };
                        return server.abort(e).await;
                    }
                    _ => {}
                }
            }
            _ => {}
        }
    }
    let wall = started.elapsed().as_secs_f64();
    let agent_drops: u64 = statuses.values().map(|s| s.dropped).sum();
    let summary = monitor.finish(&statuses, wall, server.dropped + agent_drops, steps)?;
    let stop = Control {
        kind: ControlKind::Stop,
        ..go
    };
    server.control(&stop).await?;
    println!("{summary}");
    let _ = server.out.session.close().await;
    Ok(())
}

impl Server {
    async fn control(&mut self, c: &Control) -> Result<(), String> {
        let key = self.keys.ctl(match c.kind {
            ControlKind::Go => "go",
            ControlKind::Stop => "stop",
            ControlKind::Abort => "abort",
        });
        self.out.send(&key, c).await
    }

    /// Tells every agent why the run ends, then fails with the same reason.
    async fn abort(&mut self, reason: String) -> Result<(), String> {
        let c = Control {
            kind: ControlKind::Abort,
            scenario_hash: self.setup.hash.clone(),
            start: 0,
            iterations: self.setup.spec.iterations,
            monitor_every: 0,
            reason: Some(reason.clone()),
        };
        let _ = self.control(&c).await;
        let _ = self.out.session.close().await;
        Err(reason)
    }

    fn note_drop(&mut self, reason: &str) {
        self.dropped += 1;
        tracing::warn!("env-server: dropped: {reason}");
    }

    /// Decodes a payload on `<kind>/<i>`, checking that it comes from agent i.
    fn decode_from_agent<T: serde::de::DeserializeOwned>(
        &mut self,
        m: &Incoming,
        kind: &str,
    ) -> Option<(usize, T)> {
        let chunks = self.keys.chunks(&m.key).unwrap_or_default();
        let id = match chunks.as_slice() {
            ["env", "act", i] if kind == "act" => i.parse::<usize>().ok(),
            [k, i] if *k == kind => i.parse::<usize>().ok(),
            _ => None,
        };
        let Some(id) = id.filter(|&i| i < self.setup.n()) else {
            self.note_drop(&format!("key {}: no agent of this run", m.key));
            return None;
        };
        match decode::<T>(&m.key, &m.payload, &self.run, &agent_name(id)) {
            Ok(v) => Some((id, v)),
            Err(e) => {
                self.note_drop(&e);
                None
            }
        }
    }
}
