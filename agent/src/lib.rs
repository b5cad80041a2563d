//! `agent --id i`: one DSCP agent as a process. It drives `common::agent::AgentCore` (the
//! same core as the in-process runner) over Zenoh: its state and reward come from the
//! env-server on `env/obs/<i>`, its actions go to `env/act/<i>`, and everything between
//! agents travels on the directed edge keys `edge/<from>/<to>/<kind>` of graph neighbours.
//!
//! Crash safety: at every iteration boundary the agent writes its state atomically to
//! `--state` (default `results/<run>/state/agent-<i>.json`) before anything of the next
//! iteration leaves. Restarted with the same arguments, it resumes from that file, replays
//! the iteration in flight from its keyed random streams and asks its neighbours and the env
//! (`resend/<i>`) for what it missed. While waiting, it asks again every `--resend-after`
//! seconds (lost messages), and gives up after `--patience` seconds without progress.

use clap::Parser;
use common::agent::{AgentCheckpoint, AgentCore, AgentInput, AgentOutput, DropKind};
use common::membership::{Decision, EpochSetups};
use common::rng::Who;
use common::scenario::EnvFactory;
use common::scenario::Setup;
use common::wire::{
    Control, ControlKind, Monitor, NeighbourMsg, Observation, Peer, Resend, Status, Want, Wanted,
};
use net::codec::{agent_name, decode, decode_gen};
use net::keys::Member;
use net::session::{Inbox, Incoming, Outbox};
use net::{Keys, RunArgs};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::PathBuf;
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
    #[command(flatten)]
    recovery: net::state::RecoveryArgs,
    /// Checkpoint (default file results/<run>/state/agent-<id>.json).
    #[command(flatten)]
    state: net::state::StateArgs,
    /// Leave the run after iteration T (as on SIGTERM): ask the env-server, which removes
    /// this agent from its next boundary on; send the final status; exit 0 once nobody needs
    /// this agent's messages any more.
    #[arg(long)]
    leave_at: Option<u64>,
    /// Join a running deployment as a new agent (an id beyond the run's, or a former member
    /// that left): the env-server admits it at its next boundary, with edges to
    /// `--neighbours`, and it starts from theta = 0.
    #[arg(long, requires = "neighbours")]
    join: bool,
    /// With --join: the members this agent is connected to (comma-separated ids).
    #[arg(long, value_delimiter = ',')]
    neighbours: Vec<usize>,
    /// With --join: start from this theta instead of 0 (a JSON array of |S| |A| numbers, or
    /// a run's final_theta.json and `--initial-theta-row`); it is recorded in the decision,
    /// so the replay of the log starts the agent from it too.
    #[arg(long, requires = "join")]
    initial_theta: Option<PathBuf>,
    /// With --initial-theta FILE of a run (final_theta.json): the row (agent id) to take.
    #[arg(long, requires = "initial_theta")]
    initial_theta_row: Option<usize>,
}

const OBS: usize = 0;
const EDGE: usize = 1;
pub(crate) const CTL: usize = 2;
pub(crate) const ENV_ALIVE: usize = 3;
const RESEND: usize = 4;

mod decisions;
mod join;

use decisions::{epochs_after, neighbours_ever};

/// The checkpoint file of an agent process.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AgentState {
    run: String,
    core: AgentCheckpoint,
    /// The env-server's start signal (iterations, telemetry), so a restart needs no new one.
    go: Control,
    /// The telemetry reports of the last iterations (the env may ask for them again).
    monitors: Vec<Monitor>,
    rejected: u64,
    duplicates: u64,
    /// The membership decisions of the run this agent knows (`--evict-after`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    decisions: Vec<Decision>,
    /// While decisions are possible: the core at the boundary before `core`'s (a decision
    /// may redo the iteration `core` completed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    previous: Option<AgentCheckpoint>,
}

/// The whole `agent` program: parses the command line and runs one agent process, with
/// `custom` building the environment of a `"kind": "custom"` scenario. The stock binary passes
/// `common::scenario::no_custom_env`; a crate with its own `FactoredEnv` passes its factory
/// (examples/traffic).
pub fn main_with(custom: EnvFactory) -> ExitCode {
    net::init_logging();
    let args = Args::parse();
    let who = format!("agent {}", args.id);
    net::run_program(&who, run(args, custom))
}

struct Agent {
    out: Outbox,
    keys: Keys,
    run: String,
    me: String,
    id: usize,
    core: AgentCore,
    go: Option<Control>,
    monitors: Vec<Monitor>,
    theta_before: Vec<f64>,
    /// Invalid inputs (bad input: counted and logged with the key and the reason).
    rejected: u64,
    /// Copies and stale inputs (retransmissions and duplicates: harmless).
    duplicates: u64,
    state_path: PathBuf,
    sync_state: bool,
    /// The setups of the membership epochs (one without changes).
    epochs: EpochSetups,
    /// The scenario's setup (the epochs are rebuilt from it after a decision).
    base: Arc<Setup>,
    /// The membership decisions known (their number is this agent's generation).
    decisions: Vec<Decision>,
    /// Decisions announced but not applied yet.
    announced: Option<Vec<Decision>>,
    /// While decisions are possible: the checkpoints of the last two boundaries.
    saved: Vec<AgentCheckpoint>,
    /// Inputs from a later generation than this agent's, kept until it learns the decision.
    ahead: Vec<Incoming>,
    /// Inputs to feed again (after a decision was applied).
    replay: VecDeque<Incoming>,
    /// `--leave-at`, and whether the request to leave was sent.
    leave_at: Option<u64>,
    asked_to_leave: bool,
    /// The env-server released this agent (it left on request; nobody needs it any more).
    released: bool,
    /// Not a member now, joining at this iteration (a new agent, or one that comes back).
    pending_join: Option<u64>,
    /// The env-server's liveliness token is there (an idle agent waits as long as it is).
    env_alive: bool,
    /// After the last iteration (or its last as a member): waiting for the env-server's `stop`.
    finished: bool,
    stopped: bool,
    /// Resend requests sent: [targeted, for everything held].
    asks: [u64; 2],
    /// The last input decoded was a copy sent again on request.
    copy: bool,
}

async fn run(args: Args, custom: EnvFactory) -> Result<(), String> {
    let base = Arc::new(args.common.setup_with(custom)?);
    args.common.faults.check()?;
    args.recovery.check()?;
    let id = args.id;
    let keys = args.common.keys()?;
    let run_name = args.common.net.run.clone();
    let default = PathBuf::from("results")
        .join(&run_name)
        .join("state")
        .join(format!("agent-{id}.json"));
    let (state_path, resumed): (PathBuf, Option<AgentState>) = args.state.load(default)?;
    if let Some(st) = &resumed {
        check_state(st, &state_path, id, &run_name, &base.hash)?;
    }
    // Membership changes scripted in the scenario and, after a restart, the decisions known
    // so far: every process switches at the same boundaries (ids beyond N are agents that
    // join later).
    let decisions = resumed.as_ref().map_or(Vec::new(), |s| s.decisions.clone());
    let epochs = epochs_after(&base, &decisions)?;
    let setup = epochs.at(0).clone();
    let n = setup.n();
    // A new agent joins with --join (it is in the epochs once admitted).
    let joining = args.join && resumed.is_none();
    if id >= n && !joining {
        return Err(format!(
            "agent id {id} is out of range: the scenario has {n} agents (ids 0..={}); a new agent joins a running deployment with --join --neighbours",
            n - 1
        ));
    }
    if joining && args.neighbours.is_empty() {
        return Err("--join needs --neighbours (at least one member to connect to)".into());
    }
    let initial_theta = match &args.initial_theta {
        Some(f) => join::read_theta(f, args.initial_theta_row, setup.dim())?,
        None => Vec::new(),
    };
    // The agents this one ever neighbours (their resend requests concern it).
    let mut neighbours = match joining {
        true => args.neighbours.clone(),
        false => neighbours_ever(&epochs, id),
    };
    neighbours.sort_unstable();
    neighbours.dedup();
    let config =
        args.common
            .net
            .zenoh_config(net::args::Mode::Client, &[], &["tcp/127.0.0.1:7447"])?;
    let join = Duration::from_secs_f64(args.join_timeout);
    let patience = Duration::from_secs_f64(args.recovery.patience);
    let mut timer = args.recovery.timer();
    let session = net::session::open(config, join).await?;
    let mut inbox = Inbox::default();
    // Subscriptions first, then the token: once the env-server sees the token, the
    // subscriptions are in place (the start-up barrier needs no sleeps).
    inbox.subscribe(&session, &keys.obs(id), OBS).await?;
    inbox
        .subscribe(&session, &keys.edges_into(id), EDGE)
        .await?;
    inbox.subscribe(&session, &keys.ctl_all(), CTL).await?;
    inbox
        .subscribe(&session, &keys.resend_env(), RESEND)
        .await?;
    for &l in &neighbours {
        inbox.subscribe(&session, &keys.resend(l), RESEND).await?;
    }
    inbox
        .watch_liveliness(
            &session,
            &format!("{}/alive/env/**", keys.base()),
            ENV_ALIVE,
        )
        .await?;
    let nonce = net::process_nonce();
    let alive = keys.alive_agent(id, &setup.hash, &nonce);
    // A new agent declares its token once admitted: a request with a wrong id (one already
    // taken) is refused, instead of aborting the run as a second process for that id.
    let mut _token = match joining {
        true => None,
        false => Some(net::session::declare_token(&session, &alive).await?),
    };
    let faults = args
        .common
        .faults
        .layer(Who::Agent(id), &state_path, resumed.is_some())?;
    let mut outbox = Outbox::new(session, &run_name, &agent_name(id)).with_faults(faults);
    let who = (run_name.as_str(), id, setup.hash.as_str());
    let admitted = match joining {
        true => Some(
            join::ask_to_join(
                &mut outbox,
                &mut inbox,
                &keys,
                who,
                (&neighbours, &initial_theta),
                join,
            )
            .await?,
        ),
        false => None,
    };
    if admitted.is_some() {
        _token = Some(net::session::declare_token(&outbox.session, &alive).await?);
    }
    let (epochs, decisions, core) = match &admitted {
        Some(a) => {
            let epochs = epochs_after(&base, &a.decisions)?;
            let core = AgentCore::join(epochs.at(a.first).clone(), id, None)?;
            (epochs, a.decisions.clone(), core)
        }
        None => (epochs, decisions, AgentCore::new(setup.clone(), id)),
    };
    let mut agent = Agent {
        out: outbox,
        run: run_name.clone(),
        me: agent_name(id),
        id,
        core,
        epochs,
        base,
        decisions,
        announced: None,
        saved: Vec::new(),
        ahead: Vec::new(),
        replay: VecDeque::new(),
        leave_at: args.leave_at,
        asked_to_leave: false,
        released: false,
        pending_join: None,
        env_alive: true,
        go: None,
        monitors: Vec::new(),
        theta_before: Vec::new(),
        keys,
        rejected: 0,
        duplicates: 0,
        state_path,
        sync_state: args.state.sync_state,
        finished: false,
        stopped: false,
        asks: [0, 0],
        copy: false,
    };
    let mut out = Vec::new();
    match (resumed, admitted) {
        (_, Some(a)) => {
            tracing::info!(
                "agent {id}: admitted to run `{run_name}` from iteration {} with edges to {neighbours:?}",
                a.first
            );
            agent.out.gen = agent.decisions.len() as u32;
            agent.pending_join = Some(a.first);
            agent.go = Some(a.go);
            agent.replay.extend(a.early);
            agent.save_state()?;
        }
        (Some(st), None) => {
            tracing::info!(
                "agent {id}: resuming run `{run_name}` after iteration {} from {}",
                st.core.completed,
                agent.state_path.display()
            );
            // The epoch of the completed iteration, or (an agent waiting to join) of the next.
            let c = st.core.completed;
            let s = match agent.epochs.at(c) {
                s if s.is_member(id) => s.clone(),
                _ => agent.epochs.at(c + 1).clone(),
            };
            agent.saved = st.previous.into_iter().chain([st.core.clone()]).collect();
            agent.core = AgentCore::restore(s, st.core)
                .map_err(|e| format!("checkpoint {}: {e}", agent.state_path.display()))?;
            agent.out.gen = agent.decisions.len() as u32;
            agent.go = Some(st.go);
            agent.monitors = st.monitors;
            agent.rejected = st.rejected;
            agent.duplicates = st.duplicates;
            agent.request_resend(None).await?;
        }
        (None, None) => {
            tracing::info!(
                "agent {id}: joined run `{run_name}` (scenario {} hash {}), waiting for the start",
                setup.spec.name,
                setup.hash
            );
            if !agent.epochs.at(1).is_member(id) {
                let s = agent
                    .epochs
                    .all()
                    .iter()
                    .find(|s| s.is_member(id))
                    .expect("every id of the universe is a member once")
                    .clone();
                tracing::info!("agent {id}: joins at iteration {}", s.first);
                agent.pending_join = Some(s.first);
                agent.core = AgentCore::join(s, id, None)?;
            }
            let go = agent.wait_for_go(&mut inbox, join, &setup.hash).await?;
            agent.go = Some(go);
            // The first checkpoint: a crash before iteration 1 ends restarts without `go`.
            agent.save_state()?;
        }
    }
    agent.theta_before = agent.core.theta().to_vec();
    let last = agent.go.as_ref().expect("set").iterations;
    if agent.pending_join.is_some_and(|f| f > last) {
        // Its first epoch begins after this run's last iteration: a member never, it waits
        // for the stop (the env-server expects no status from it).
        tracing::info!(
            "agent {id}: joins at iteration {}, after this run's last ({last}): idle until the end",
            agent.pending_join.unwrap_or(0)
        );
        agent.finished = true;
    } else if agent.pending_join.is_some() {
        // Joining later: the first input of that iteration starts it.
    } else if agent.core.completed() < last {
        let next = agent.core.completed() + 1;
        agent.begin(next, &mut out).await?;
    } else {
        agent.finish().await?;
    }
    // SIGTERM: a request to leave the run (graceful), not a crash.
    let terminated = Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let flag = terminated.clone();
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .map_err(|e| format!("cannot handle SIGTERM: {e}"))?;
        tokio::spawn(async move {
            term.recv().await;
            flag.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }
    let mut progress = Instant::now();
    // The outputs in `out` answer a resend request.
    let mut answered = false;
    timer.waiting_for(agent.core.wanted().as_ref());
    let mut next_ask = Instant::now() + timer.timeout();
    loop {
        // A finished iteration is durable before anything of the next one leaves.
        if out.iter().any(|o| matches!(o, AgentOutput::Done(_))) {
            agent.save_state_with_report(&out)?;
        }
        for o in std::mem::take(&mut out) {
            agent.publish(o, &mut out, answered).await?;
        }
        answered = false;
        if !out.is_empty() {
            continue;
        }
        if agent.finished && agent.released && !agent.stopped {
            tracing::info!(
                "{}: left the run; nobody needs its messages any more",
                agent.me
            );
            agent.stopped = true;
        }
        if agent.stopped {
            tracing::info!(
                "{}: resend timer at the end: {}",
                agent.me,
                timer.describe()
            );
            return agent.close().await;
        }
        // A message the fault layer held back goes out once this burst is over (it arrives
        // after the ones sent behind it).
        agent.out.release_held().await?;
        let due = agent.leave_at.is_some_and(|t| agent.core.completed() >= t);
        if (due || terminated.load(std::sync::atomic::Ordering::SeqCst)) && !agent.asked_to_leave {
            agent.ask_to_leave().await?;
        }
        let next = match agent.replay.pop_front() {
            Some(m) => Some(m),
            None => inbox.next_before(next_ask.min(progress + patience)).await,
        };
        let Some(m) = next else {
            // Not a member now (gone for good, or joining later): nothing to wait for but the
            // env-server, as long as it is there.
            if (agent.pending_join.is_some() || agent.left()) && agent.env_alive && !agent.stopped {
                progress = Instant::now();
                next_ask = progress + patience;
                continue;
            }
            if Instant::now() >= progress + patience {
                let what = if agent.finished {
                    "the env-server to confirm the end of the run".to_string()
                } else {
                    agent.core.waiting_for()
                };
                return Err(format!("waited {patience:?} without progress for {what}"));
            }
            // The one message missing, unless the wait has reached --resend-after.
            let want = agent.core.wanted().filter(|_| !timer.at_bound());
            agent.request_resend(want).await?;
            timer.backed_off();
            next_ask = Instant::now() + timer.timeout();
            continue;
        };
        let key = m.key.clone();
        let input = agent.input(m, &setup.hash).await?;
        if let Some(decisions) = agent.announced.take() {
            agent.apply(decisions, &mut out).await?;
            // A new agent may neighbour this one: its resend requests concern us.
            for l in neighbours_ever(&agent.epochs, id) {
                if !neighbours.contains(&l) {
                    neighbours.push(l);
                    let key = agent.keys.resend(l);
                    inbox.subscribe(&agent.out.session, &key, RESEND).await?;
                }
            }
            progress = Instant::now();
            timer.waiting_for(agent.core.wanted().as_ref());
            next_ask = progress + timer.timeout();
        }
        if let Some(input) = input {
            // Progress: an input the core took (answering a peer's resend request is not:
            // peers that wait on each other must not keep each other waiting forever).
            let answer = matches!(input, AgentInput::Resend { .. } | AgentInput::Want { .. });
            answered = answer;
            let iteration = match &input {
                AgentInput::Observation(o) => Some(o.iteration),
                AgentInput::Neighbour(m) => Some(m.iteration),
                _ => None,
            };
            agent
                .core
                .handle(input, &mut out)
                .map_err(|e| e.to_string())?;
            // A joining agent starts with the first input of its first iteration (filed
            // early by the core: the others have begun it).
            if let (Some(f), Some(t)) = (agent.pending_join, iteration) {
                if t == f && agent.core.is_idle() {
                    agent.begin(f, &mut out).await?;
                }
            }
            // Rejections of this input are logged with its key (later ones, of inputs filed
            // early, name the sender and kind).
            for o in out.iter_mut() {
                if let AgentOutput::Dropped { reason, .. } = o {
                    *reason = format!("key {key}: {reason}");
                }
            }
            if !answer && !out.iter().any(|o| matches!(o, AgentOutput::Dropped { .. })) {
                let now = Instant::now();
                timer.progress(now - progress, agent.copy);
                timer.waiting_for(agent.core.wanted().as_ref());
                progress = now;
                next_ask = progress + timer.timeout();
            }
        }
    }
}

/// A checkpoint must belong to this agent, run and scenario.
fn check_state(
    st: &AgentState,
    path: &std::path::Path,
    id: usize,
    run: &str,
    hash: &str,
) -> Result<(), String> {
    let p = path.display();
    if st.core.id != id {
        return Err(format!(
            "checkpoint {p}: field `core.id` is {}, this is agent {id}",
            st.core.id
        ));
    }
    if st.run != run {
        return Err(format!(
            "checkpoint {p}: field `run` is `{}`, this run is `{run}` (use --fresh to start over)",
            st.run
        ));
    }
    if st.core.scenario_hash != hash || st.go.scenario_hash != hash {
        return Err(format!(
            "checkpoint {p}: field `core.scenario_hash` is {}, the scenario given has hash {hash}: restart with the same scenario and overrides, or --fresh",
            st.core.scenario_hash
        ));
    }
    Ok(())
}

impl Agent {
    /// Publishes one output; `resent`: it answers a resend request (marked as a copy).
    async fn publish(
        &mut self,
        o: AgentOutput,
        out: &mut Vec<AgentOutput>,
        resent: bool,
    ) -> Result<(), String> {
        match o {
            AgentOutput::Act(a) => {
                let key = self.keys.act(self.id);
                self.out.send_copy(&key, &a, resent).await?
            }
            AgentOutput::Send(m) => {
                let key = self.keys.edge(m.from, m.to, m.body.kind());
                self.out.send_copy(&key, &m, resent).await?
            }
            AgentOutput::Done(t) => {
                if let Some(r) = self.monitors.last().filter(|r| r.iteration == t).cloned() {
                    self.out.send(&self.keys.monitor(self.id), &r).await?;
                }
                self.theta_before = self.core.theta().to_vec();
                if t == self.go.as_ref().expect("running").iterations {
                    self.finish().await?;
                } else {
                    self.begin(t + 1, out).await?;
                }
            }
            AgentOutput::Dropped { kind, reason } => self.note_drop(kind, &reason),
        }
        Ok(())
    }

    /// Starts iteration t under the epoch it belongs to: at a boundary the core switches to
    /// the new epoch, a joining agent begins with a fresh core, and one that is not a member
    /// waits (to join later) or has left for good (its final status, then it waits for
    /// `stop`, answering resend requests for its last iteration meanwhile).
    async fn begin(&mut self, t: u64, out: &mut Vec<AgentOutput>) -> Result<(), String> {
        let s = self.epochs.at(t).clone();
        if !s.is_member(self.id) {
            let later = self
                .epochs
                .all()
                .iter()
                .find(|e| e.first > t && e.is_member(self.id))
                .cloned();
            return match later {
                Some(e) => {
                    tracing::info!(
                        "{}: not a member from iteration {t}; joins again at {}",
                        self.me,
                        e.first
                    );
                    self.pending_join = Some(e.first);
                    self.core = AgentCore::join(e, self.id, None)?;
                    Ok(())
                }
                None => {
                    tracing::info!("{}: leaves the run after iteration {} (not a member of the epoch from {t})", self.me, t - 1);
                    self.finish().await
                }
            };
        }
        self.pending_join = None;
        // A new epoch begins at t (compared by its first iteration: after a decision the
        // epochs before it are built again, the same).
        if self.core.setup().first != s.first {
            let r = self.core.switch_epoch(s.clone())?;
            tracing::info!(
                "{}: iteration {t} begins a new epoch ({} members, {} neighbours): {} push-sum rows kept, {} restarted",
                self.me,
                s.n_members(),
                s.graph.degree(self.id),
                r.kept,
                r.restarted
            );
        }
        self.core
            .handle(AgentInput::Start(t), out)
            .map_err(|e| e.to_string())
    }

    /// After the last iteration: the final status, then wait for `stop`.
    async fn finish(&mut self) -> Result<(), String> {
        self.finished = true;
        let status = self.status();
        self.out.send(&self.keys.status(self.id), &status).await
    }

    fn status(&self) -> Status {
        Status {
            iteration: self.core.completed(),
            theta: self.core.theta().to_vec(),
            dropped: self.rejected,
            duplicates: self.duplicates,
            peak_rss_mib: common::metrics::peak_rss_mib(),
            leaving: false,
            join: None,
        }
    }

    /// Asks the neighbours and the env for `want`, or for everything of the iteration in
    /// progress (None).
    async fn request_resend(&mut self, want: Option<Want>) -> Result<(), String> {
        self.asks[want.is_none() as usize] += 1;
        let ask = Resend {
            since: self.core.completed() + 1,
            want,
        };
        tracing::debug!("{}: asking again for {ask}", self.me);
        self.out.send(&self.keys.resend(self.id), &ask).await
    }

    /// Before the start: files early inputs with the core; returns the `go` signal.
    async fn wait_for_go(
        &mut self,
        inbox: &mut Inbox,
        join: Duration,
        hash: &str,
    ) -> Result<Control, String> {
        let deadline = Instant::now() + join;
        loop {
            let Some(m) = inbox.next_before(deadline).await else {
                return Err(format!(
                    "the env-server did not start run `{}` within {join:?}",
                    self.run
                ));
            };
            if m.source == CTL {
                let Some(c) = self.control(&m) else { continue };
                return match c.kind {
                    ControlKind::Go if c.scenario_hash != hash => Err(format!(
                        "the env-server runs scenario hash {}, this agent {hash}",
                        c.scenario_hash
                    )),
                    ControlKind::Go => Ok(c),
                    ControlKind::Abort => Err(format!(
                        "the env-server aborted the run before it started: {}",
                        c.reason.unwrap_or_default()
                    )),
                    ControlKind::Stop => Err("the env-server stopped the run before it started (a finished run of the same name?)".into()),
                    ControlKind::Members => continue, // decisions come after the start

                };
            }
            if let Some(input) = self.input(m, hash).await? {
                let mut out = Vec::new();
                self.core
                    .handle(input, &mut out)
                    .map_err(|e| e.to_string())?;
                for o in out {
                    if let AgentOutput::Dropped { kind, reason } = o {
                        self.note_drop(kind, &reason);
                    }
                }
            }
        }
    }

    fn control(&mut self, m: &Incoming) -> Option<Control> {
        match decode::<Control>(&m.key, &m.payload, &self.run, "env") {
            Ok(c) => Some(c),
            Err(e) => {
                self.reject(&e);
                None
            }
        }
    }

    /// Decodes a sample into a core input (None: dropped, or handled here).
    async fn input(&mut self, m: Incoming, hash: &str) -> Result<Option<AgentInput>, String> {
        self.copy = false;
        match m.source {
            OBS => match decode_gen::<Observation>(&m.key, &m.payload, &self.run, "env") {
                Ok((o, copy, gen)) => {
                    self.copy = copy;
                    Ok(self.if_current(m, gen, o.iteration, AgentInput::Observation(o)))
                }
                Err(e) => Ok(self.reject(&e)),
            },
            EDGE => {
                let chunks = self.keys.chunks(&m.key).unwrap_or_default();
                let (from, to, kind) = match chunks.as_slice() {
                    ["edge", from, to, kind] => (from.parse::<usize>().ok(), to.parse::<usize>().ok(), *kind),
                    _ => (None, None, ""),
                };
                let Some(from) = from else { return Ok(self.reject(&format!("key {}: not an edge key", m.key))) };
                match decode_gen::<NeighbourMsg>(&m.key, &m.payload, &self.run, &agent_name(from)) {
                    Ok((msg, copy, gen)) if msg.from == from && Some(msg.to) == to && msg.body.kind() == kind => {
                        self.copy = copy;
                        let t = msg.iteration;
                        Ok(self.if_current(m, gen, t, AgentInput::Neighbour(msg)))
                    }
                    Ok(_) => Ok(self.reject(&format!("key {}: the message's sender, receiver or kind differs from its key", m.key))),
                    Err(e) => Ok(self.reject(&e)),
                }
            }
            RESEND => {
                let chunks = self.keys.chunks(&m.key).unwrap_or_default();
                let to = match chunks.as_slice() {
                    ["resend", "env"] => Some(Peer::Env),
                    ["resend", l] => l.parse().ok().map(Peer::Agent),
                    _ => None,
                };
                let Some(to) = to else { return Ok(self.reject(&format!("key {}: not a resend key", m.key))) };
                let sender = match to {
                    Peer::Env => "env".to_string(),
                    Peer::Agent(l) => agent_name(l),
                };
                let ask = match decode::<Resend>(&m.key, &m.payload, &self.run, &sender) {
                    Ok(a) => a,
                    Err(e) => return Ok(self.reject(&e)),
                };
                match ask.want {
                    Some(want) => {
                        // The env waits for our action of a step whose observation we still
                        // wait for: the observation was lost on its way here. Ask for it now
                        // (the env's timeout for actions is short) instead of at our own.
                        let lost_obs = self.core.wanted().filter(|w| {
                            to == Peer::Env
                                && want.from.contains(&self.id)
                                && w.iteration == want.iteration
                                && matches!((w.what, want.what), (Wanted::Observation { step: a }, Wanted::Action { step: b }) if a == b)
                        });
                        if lost_obs.is_some() {
                            self.request_resend(lost_obs).await?;
                        }
                        Ok(Some(AgentInput::Want { to, want }))
                    }
                    None => {
                        if to == Peer::Env {
                            self.resend_to_env(ask.since).await?;
                        }
                        Ok(Some(AgentInput::Resend { to, since: ask.since }))
                    }
                }
            }
            CTL => match self.control(&m) {
                // Say what this agent itself waited for: after a stall, that names who held it up.
                Some(c) if c.kind == ControlKind::Abort => Err(format!("the env-server aborted the run: {}; agent {} was waiting for {}", c.reason.unwrap_or_default(), self.id, self.core.waiting_for())),
                Some(c) if c.kind == ControlKind::Stop && self.finished => {
                    self.stopped = true;
                    Ok(None)
                }
                Some(c) if c.kind == ControlKind::Members => {
                    if c.decisions.len() > self.decisions.len() {
                        self.announced = Some(c.decisions);
                    }
                    if c.released.contains(&self.id) {
                        self.released = true;
                    }
                    Ok(None)
                }
                _ => Ok(None),
            },
            ENV_ALIVE => match (m.kind, self.keys.member(&m.key)) {
                (SampleKind::Delete, _) => {
                    self.env_alive = false;
                    tracing::warn!("{}: the env-server left (its liveliness token is gone); waiting for it to come back", self.me);
                    Ok(None)
                }
                (SampleKind::Put, Ok(Member::Env { hash: h, .. })) if h != hash => {
                    Err(format!("the env-server runs scenario hash {h}, this agent {hash}: start every process with the same scenario and overrides"))
                }
                (SampleKind::Put, _) => {
                    self.env_alive = true;
                    Ok(None)
                }
            },
            _ => Ok(None),
        }
    }

    /// The env asked again: the telemetry and final status it may have missed (the core
    /// answers for the actions).
    async fn resend_to_env(&mut self, since: u64) -> Result<(), String> {
        for r in self
            .monitors
            .iter()
            .filter(|r| r.iteration >= since)
            .cloned()
            .collect::<Vec<_>>()
        {
            self.out.send(&self.keys.monitor(self.id), &r).await?;
        }
        if self.finished {
            let status = self.status();
            self.out.send(&self.keys.status(self.id), &status).await?;
        }
        Ok(())
    }

    fn reject(&mut self, reason: &str) -> Option<AgentInput> {
        self.note_drop(DropKind::Invalid, reason);
        None
    }

    fn note_drop(&mut self, kind: DropKind, reason: &str) {
        if kind == DropKind::Invalid {
            self.rejected += 1;
            tracing::warn!("{}: rejected input: {reason}", self.me);
        } else {
            self.duplicates += 1;
            tracing::debug!("{}: ignored ({kind:?}): {reason}", self.me);
        }
    }

    /// Files the telemetry report of the iteration that `out` completes (if one is due) and
    /// writes the checkpoint.
    fn save_state_with_report(&mut self, out: &[AgentOutput]) -> Result<(), String> {
        let go = self.go.as_ref().expect("running");
        for o in out {
            if let AgentOutput::Done(t) = *o {
                if go.monitor_every > 0 && (t % go.monitor_every == 0 || t == go.iterations) {
                    self.monitors.push(Monitor {
                        iteration: t,
                        theta_before: self.theta_before.clone(),
                        theta_after: self.core.theta().to_vec(),
                        estimates: self.core.estimates().as_slice().to_vec(),
                    });
                    if self.monitors.len() > 2 {
                        self.monitors.remove(0);
                    }
                }
            }
        }
        self.save_state()
    }

    fn save_state(&mut self) -> Result<(), String> {
        let go = self.go.clone().expect("running");
        let core = self.core.checkpoint();
        // The last boundary (a leave decided there restarts the iteration begun since), and
        // while decisions are possible the one before (an eviction may redo the iteration
        // just completed).
        self.saved.retain(|c| c.completed < core.completed);
        self.saved.push(core.clone());
        let keep = if go.decisions_possible { 2 } else { 1 };
        while self.saved.len() > keep {
            self.saved.remove(0);
        }
        let previous = match self.saved.len() {
            2 => Some(self.saved[0].clone()),
            _ => None,
        };
        let st = AgentState {
            run: self.run.clone(),
            core,
            go,
            monitors: self.monitors.clone(),
            rejected: self.rejected,
            duplicates: self.duplicates,
            decisions: self.decisions.clone(),
            previous,
        };
        net::state::save(&self.state_path, &st, self.sync_state)
    }

    /// The env-server confirmed the end: the checkpoint is no longer needed.
    async fn close(self) -> Result<(), String> {
        net::state::remove(&self.state_path)?;
        tracing::info!(
            "{}: done after iteration {} ({} inputs rejected, {} copies ignored; resend requests: {} targeted, {} for everything{})",
            self.me,
            self.core.completed(),
            self.rejected,
            self.duplicates,
            self.asks[0],
            self.asks[1],
            self.out
                .fault_summary()
                .map(|s| format!("; {s}"))
                .unwrap_or_default()
        );
        let _ = self.out.session.close().await;
        Ok(())
    }
}
