//! `agent --id i`: one DSCP agent as a process. It drives `common::agent::AgentCore` (the
//! same core as the in-process runner) over Zenoh: its state and reward come from the
//! env-server on `env/obs/<i>`, its actions go to `env/act/<i>`, and everything between
//! agents travels on the directed edge keys `edge/<from>/<to>/<kind>` of graph neighbours.

use clap::Parser;
use common::agent::{AgentCore, AgentInput, AgentOutput};
use common::wire::{Control, ControlKind, Monitor, NeighbourMsg, Observation, Status};
use net::codec::{agent_name, decode};
use net::keys::Member;
use net::session::{Inbox, Incoming, Outbox};
use net::{Keys, RunArgs};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::sample::SampleKind;

#[derive(Parser)]
#[command(name = "agent", about = "One DSCP agent process (Zenoh)")]
struct Args {
    /// This agent's id, 0..N-1.
    #[arg(long)]
    id: usize,
    #[command(flatten)]
    common: RunArgs,
    /// Seconds to wait for the router and for the env-server's start signal.
    #[arg(long, default_value_t = 30.0)]
    join_timeout: f64,
    /// Seconds any single wait of the run may take before the agent gives up.
    #[arg(long, default_value_t = 30.0)]
    step_timeout: f64,
}

const OBS: usize = 0;
const EDGE: usize = 1;
const CTL: usize = 2;
const ENV_ALIVE: usize = 3;

#[tokio::main(flavor = "multi_thread", worker_threads = 1)]
async fn main() -> ExitCode {
    net::init_logging();
    let args = Args::parse();
    let who = format!("agent {}", args.id);
    net::exit_code(&who, run(args).await)
}

struct Agent {
    out: Outbox,
    keys: Keys,
    run: String,
    me: String,
    core: AgentCore,
    dropped: u64,
}

async fn run(args: Args) -> Result<(), String> {
    let setup = Arc::new(args.common.setup()?);
    let n = setup.n();
    if args.id >= n {
        return Err(format!(
            "agent id {} is out of range: the scenario has {n} agents (ids 0..={})",
            args.id,
            n - 1
        ));
    }
    let keys = args.common.keys()?;
    let config =
        args.common
            .net
            .zenoh_config(net::args::Mode::Client, &[], &["tcp/127.0.0.1:7447"])?;
    let join = Duration::from_secs_f64(args.join_timeout);
    let step = Duration::from_secs_f64(args.step_timeout);
    let session = net::session::open(config, join).await?;
    let mut inbox = Inbox::default();
    // Subscriptions first, then the token: once the env-server sees the token, the
    // subscriptions are in place (the start-up barrier needs no sleeps).
    inbox.subscribe(&session, &keys.obs(args.id), OBS).await?;
    inbox
        .subscribe(&session, &keys.edges_into(args.id), EDGE)
        .await?;
    inbox.subscribe(&session, &keys.ctl_all(), CTL).await?;
    inbox
        .watch_liveliness(
            &session,
            &format!("{}/alive/env/**", keys.base()),
            ENV_ALIVE,
        )
        .await?;
    let nonce = net::process_nonce();
    let _token = session
        .liveliness()
        .declare_token(keys.alive_agent(args.id, &setup.hash, &nonce))
        .await
        .map_err(|e| format!("cannot declare the liveliness token: {e}"))?;
    tracing::info!(
        "agent {}: joined run `{}` (scenario {} hash {}), waiting for the start",
        args.id,
        args.common.net.run,
        setup.spec.name,
        setup.hash
    );

    let mut agent = Agent {
        out: Outbox::new(session, &args.common.net.run, &agent_name(args.id)),
        run: args.common.net.run.clone(),
        me: agent_name(args.id),
        core: AgentCore::new(setup.clone(), args.id),
        keys,
        dropped: 0,
    };
    // The join barrier: wait for `go` (inputs that arrive early are filed by the core).
    let deadline = Instant::now() + join;
    let go = loop {
        let Some(m) = inbox.next_before(deadline).await else {
            return Err(format!(
                "the env-server did not start run `{}` within {join:?}",
                agent.run
            ));
        };
        if let Some(go) = agent.on_message(m, &setup.hash)? {
            break go;
        }
    };
    if go.kind != ControlKind::Go {
        return Err(format!(
            "the env-server aborted the run before it started: {}",
            go.reason.unwrap_or_default()
        ));
    }
    if go.scenario_hash != setup.hash {
        return Err(format!(
            "the env-server runs scenario hash {}, this agent {}",
            go.scenario_hash, setup.hash
        ));
    }
    let last = go.iterations;
    let mut out = Vec::new();
    agent
        .core
        .handle(AgentInput::Start(go.start), &mut out)
        .map_err(|e| e.to_string())?;
    let mut theta_before = agent.core.theta().to_vec();
    let mut deadline = Instant::now() + step;
    loop {
        // Publish what the core produced.
        for o in std::mem::take(&mut out) {
            match o {
                AgentOutput::Act(a) => agent.out.send(&agent.keys.act(args.id), &a).await?,
                AgentOutput::Send(m) => {
                    let key = agent.keys.edge(m.from, m.to, m.body.kind());
                    agent.out.send(&key, &m).await?
                }
                AgentOutput::Done(t) => {
                    if go.monitor_every > 0 && (t % go.monitor_every == 0 || t == last) {
                        let report = Monitor {
                            iteration: t,
                            theta_before: theta_before.clone(),
                            theta_after: agent.core.theta().to_vec(),
                            estimates: agent.core.estimates().as_slice().to_vec(),
                        };
                        agent
                            .out
                            .send(&agent.keys.monitor(args.id), &report)
                            .await?;
                    }
                    if t == last {
                        let status = Status {
                            iteration: t,
                            theta: agent.core.theta().to_vec(),
                            dropped: agent.dropped,
                            peak_rss_mib: common::metrics::peak_rss_mib(),
                        };
                        agent.out.send(&agent.keys.status(args.id), &status).await?;
                        return agent.wait_for_stop(&mut inbox, step).await;
                    }
                    theta_before = agent.core.theta().to_vec();
                    agent
                        .core
                        .handle(AgentInput::Start(t + 1), &mut out)
                        .map_err(|e| e.to_string())?;
                }
                AgentOutput::Dropped { kind, reason } => {
                    agent.dropped += 1;
                    tracing::warn!("agent {}: dropped input ({kind:?}): {reason}", args.id);
                }
            }
        }
        if !out.is_empty() {
            continue;
        }
        let Some(m) = inbox.next_before(deadline).await else {
            return Err(format!("waited {step:?} for {}", agent.core.waiting_for()));
        };
        if let Some(input) = agent.input(m, &setup.hash)? {
            agent
                .core
                .handle(input, &mut out)
                .map_err(|e| e.to_string())?;
            deadline = Instant::now() + step;
        }
    }
}

impl Agent {
    /// Before the start: files early inputs with the core; returns the control message.
    fn on_message(&mut self, m: Incoming, hash: &str) -> Result<Option<Control>, String> {
        if m.source == CTL {
            return Ok(self.control(&m));
        }
        if let Some(input) = self.input(m, hash)? {
            let mut out = Vec::new();
            self.core
                .handle(input, &mut out)
                .map_err(|e| e.to_string())?;
            debug_assert!(
                out.iter().all(|o| matches!(o, AgentOutput::Dropped { .. })),
                "no output before Start"
            );
        }
        Ok(None)
    }

    fn control(&mut self, m: &Incoming) -> Option<Control> {
        match decode::<Control>(&m.key, &m.payload, &self.run, "env") {
            Ok(c) => Some(c),
            Err(e) => {
                self.drop_input(&e);
                None
            }
        }
    }

    /// Decodes a sample into a core input (None: dropped or not for the core).
    fn input(&mut self, m: Incoming, hash: &str) -> Result<Option<AgentInput>, String> {
        match m.source {
            OBS => match decode::<Observation>(&m.key, &m.payload, &self.run, "env") {
                Ok(o) => Ok(Some(AgentInput::Observation(o))),
                Err(e) => Ok(self.drop_input(&e)),
            },
            EDGE => {
                let chunks = self.keys.chunks(&m.key).unwrap_or_default();
                let (from, to, kind) = match chunks.as_slice() {
                    ["edge", from, to, kind] => (from.parse::<usize>().ok(), to.parse::<usize>().ok(), *kind),
                    _ => (None, None, ""),
                };
                let Some(from) = from else { return Ok(self.drop_input(&format!("key {}: not an edge key", m.key))) };
                match decode::<NeighbourMsg>(&m.key, &m.payload, &self.run, &agent_name(from)) {
                    Ok(msg) if msg.from == from && Some(msg.to) == to && msg.body.kind() == kind => Ok(Some(AgentInput::Neighbour(msg))),
                    Ok(_) => Ok(self.drop_input(&format!("key {}: the message's sender, receiver or kind differs from its key", m.key))),
                    Err(e) => Ok(self.drop_input(&e)),
                }
            }
            CTL => match self.control(&m) {
                Some(c) if c.kind == ControlKind::Abort => Err(format!("the env-server aborted the run: {}", c.reason.unwrap_or_default())),
                _ => Ok(None),
            },
            ENV_ALIVE => match (m.kind, self.keys.member(&m.key)) {
                (SampleKind::Delete, _) => Err("the env-server left the run (its liveliness token is gone)".into()),
                (SampleKind::Put, Ok(Member::Env { hash: h, .. })) if h != hash => {
                    Err(format!("the env-server runs scenario hash {h}, this agent {hash}: start every process with the same scenario and overrides"))
                }
                _ => Ok(None),
            },
            _ => Ok(None),
        }
    }

    fn drop_input(&mut self, reason: &str) -> Option<AgentInput> {
        self.dropped += 1;
        tracing::warn!("{}: dropped: {reason}", self.me);
        None
    }

    /// After the last iteration: waits for the env-server's `stop` (it sends it once it has
    /// every agent's final status, before it leaves).
    async fn wait_for_stop(&mut self, inbox: &mut Inbox, step: Duration) -> Result<(), String> {
        let deadline = Instant::now() + step;
        loop {
            let Some(m) = inbox.next_before(deadline).await else {
                return Err(format!(
                    "finished, but the env-server did not confirm the end within {step:?}"
                ));
            };
            if m.source == CTL {
                if let Some(c) = self.control(&m) {
                    match c.kind {
                        ControlKind::Stop => break,
                        ControlKind::Abort => {
                            return Err(format!(
                                "the env-server aborted the run: {}",
                                c.reason.unwrap_or_default()
                            ))
                        }
                        ControlKind::Go => {}
                    }
                }
            } else if m.source == ENV_ALIVE && m.kind == SampleKind::Delete {
                return Err("the env-server left before confirming the end of the run".into());
            }
        }
        tracing::info!(
            "{}: done after iteration {} ({} inputs dropped)",
            self.me,
            self.core.completed(),
            self.dropped
        );
        let _ = self.out.session.close().await;
        Ok(())
    }
}
