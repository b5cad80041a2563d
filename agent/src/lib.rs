//! `agent --id i`: one DSCP agent as a process. It drives `common::protocol::agent::AgentCore` (the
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
use common::protocol::agent::{AgentCheckpoint, AgentCore, AgentInput, AgentOutput};
use common::protocol::epochs::EpochSetups;
use common::protocol::membership::Decision;
use common::protocol::scenario::EnvFactory;
use common::protocol::scenario::Setup;
use common::protocol::wire::{Control, ControlKind, HostedAction, Monitor, Resend, Status, Want};
use delivery::Delivery;
use host::{Links, Local};
use net::session::{Incoming, Outbox};
use net::{Keys, RunArgs};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::cell::RefCell;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::process::ExitCode;
use std::rc::Rc;
use std::sync::Arc;
use zenoh::sample::SampleKind;

#[derive(Parser)]
#[command(name = "agent", about = "One DSCP agent process (Zenoh)")]
struct Args {
    /// This agent's id, 0..N-1 (one agent in this process).
    #[arg(long, required_unless_present_any = ["ids", "show_checkpoint"], conflicts_with = "ids")]
    id: Option<usize>,
    /// An agent host: run these agents (ids and ranges, `0-249` or `0-9,20-29`) in this one
    /// process with one Zenoh session. Edges between them are delivered in memory, edges to
    /// other processes go over Zenoh on the usual keys, and the env-server sends and takes
    /// one message per host per step (`env/obs/host/<h>`, `env/act/host/<h>`). Checkpoints
    /// are one file per host (`--state` is then a folder; `<state>/host-<h>.msgpack`, every
    /// agent's), so a host restarts like any agent; a host also resumes agents from their own
    /// files (`agent-<id>.json`, of processes of their own before).
    #[arg(long)]
    ids: Option<String>,
    /// Print a checkpoint file as JSON and exit: an agent's (`agent-<id>.json`) or a host's
    /// (`host-<h>.msgpack`, binary).
    #[arg(long, value_name = "FILE")]
    show_checkpoint: Option<PathBuf>,
    /// With --ids: the host's name in its keys (default `h<first id>`).
    #[arg(long, requires = "ids")]
    host_name: Option<String>,
    /// With --ids: also publish the edge messages delivered in memory, so that Zenoh tools
    /// see every message (the receivers in this host ignore those copies).
    #[arg(long, requires = "ids")]
    publish_internal: bool,
    #[command(flatten)]
    common: RunArgs,
    /// Seconds to wait for the router and for the env-server's start signal.
    #[arg(long, default_value_t = 30.0)]
    join_timeout: f64,
    #[command(flatten)]
    recovery: net::state::RecoveryArgs,
    /// Checkpoint (default file results/<run>/state/agent-<id>.json; with --ids a folder,
    /// default results/<run>/state, holding agent-<id>.json of each agent).
    #[command(flatten)]
    state: net::state::StateArgs,
    /// Leave the run after iteration T (as on SIGTERM): ask the env-server, which removes
    /// this agent from its next boundary on; send the final status; exit 0 once nobody needs
    /// this agent's messages any more.
    #[arg(long)]
    leave_at: Option<u64>,
    /// Change this agent's neighbours after iteration T (a robot that moved) to the members
    /// of `--move-to`: the env-server decides it at its next boundary (the edges to the
    /// neighbours no longer named removed, those to the new ones added) or refuses it with
    /// the reason in its log; this agent goes on either way.
    #[arg(long, requires = "move_to")]
    move_at: Option<u64>,
    /// With --move-at: the new neighbours (comma-separated ids).
    #[arg(long, value_delimiter = ',', requires = "move_at")]
    move_to: Vec<usize>,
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

mod decisions;
mod delivery;
mod host;
mod inputs;
mod join;

/// The checkpoint file of an agent process.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
/// (Borrowed from the agent when written, so a checkpoint of each iteration copies nothing
/// before it is encoded; owned when read.)
pub(crate) struct AgentState<'a> {
    run: Cow<'a, str>,
    core: Cow<'a, AgentCheckpoint>,
    /// The env-server's start signal (iterations, telemetry), so a restart needs no new one.
    go: Cow<'a, Control>,
    /// The telemetry reports of the last iterations (the env may ask for them again).
    monitors: Cow<'a, [Monitor]>,
    rejected: u64,
    duplicates: u64,
    /// The membership decisions of the run this agent knows (`--evict-after`).
    #[serde(default, skip_serializing_if = "no_decisions")]
    decisions: Cow<'a, [Decision]>,
    /// While decisions are possible: the core at the boundary before `core`'s (a decision
    /// may redo the iteration `core` completed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    previous: Option<Cow<'a, AgentCheckpoint>>,
}

#[allow(clippy::ptr_arg)] // (serde hands it the field)
fn no_decisions(d: &Cow<[Decision]>) -> bool {
    d.is_empty()
}

/// The whole `agent` program: parses the command line and runs one agent process, with
/// `custom` building the environment of a `"kind": "custom"` scenario. The stock binary passes
/// `common::protocol::scenario::no_custom_env`; a crate with its own `FactoredEnv` passes its factory
/// (examples/traffic).
pub fn main_with(custom: EnvFactory) -> ExitCode {
    net::init_logging();
    let args = Args::parse();
    if let Some(file) = &args.show_checkpoint {
        return match host::show_checkpoint(file) {
            Ok(json) => {
                println!("{json}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("agent: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let who = match (&args.id, &args.ids) {
        (Some(i), _) => format!("agent {i}"),
        (None, ids) => format!("agent host {}", ids.as_deref().unwrap_or("")),
    };
    net::run_program(&who, host::run(args, custom))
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
    /// How often a decision sent this agent back to an earlier boundary: an iteration it
    /// completes again after one is saved and reported again (`host.rs`).
    rewinds: u64,
    /// Inputs from a later generation than this agent's, kept until it learns the decision.
    ahead: Vec<Delivery>,
    /// Inputs to feed again (after a decision was applied).
    replay: VecDeque<Delivery>,
    /// The other agents of this process and the messages between them (`host.rs`).
    links: Rc<RefCell<Links>>,
    /// `--leave-at`, and whether the request to leave was sent.
    leave_at: Option<u64>,
    asked_to_leave: bool,
    /// `--move-at` and `--move-to`, until the request is sent.
    move_at: Option<(u64, Vec<usize>)>,
    /// The env-server released this agent (it left on request; nobody needs it any more).
    released: bool,
    /// Not a member now, joining at this iteration (a new agent, or one that comes back).
    pending_join: Option<u64>,
    /// Admitted by a live join (`--join`): its first iteration began at the admission.
    live_join: bool,
    /// Out of the run and coming back later: the core of its last iteration as a member,
    /// which answers its former neighbours' resend requests for that iteration (a message
    /// lost at the boundary, with a router that restarted, say) until it comes back.
    left_core: Option<AgentCore>,
    /// The env-server's liveliness token is there (an idle agent waits as long as it is).
    env_alive: bool,
    /// After the last iteration (or its last as a member): waiting for the env-server's `stop`.
    finished: bool,
    stopped: bool,
    /// Resend requests sent: [targeted, for everything held].
    asks: [u64; 2],
    /// The last input decoded was a copy sent again on request.
    copy: bool,
    /// In a host: this agent's checkpoint, encoded, for the host's file (`host.rs`), and
    /// whether it is newer than the file on disk.
    encoded: Option<Vec<u8>>,
    unsaved: bool,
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
                let batched = self.links.borrow().batch.is_some();
                if batched {
                    // In the host's batch of this burst (copies sent on request in a batch
                    // of their own, marked as copies).
                    let gen = self.out.gen;
                    let mut links = self.links.borrow_mut();
                    let to = match resent {
                        false => &mut links.acts,
                        true => &mut links.copies,
                    };
                    to.push(HostedAction {
                        id: self.id,
                        gen,
                        act: a,
                    });
                } else {
                    let key = self.keys.act(self.id);
                    self.out.send_copy(&key, &a, resent).await?
                }
            }
            AgentOutput::Send(m) => {
                let local = self.links.borrow().local.get(&m.to).copied();
                if local.is_none() || self.links.borrow().publish_internal {
                    let key = self.keys.edge(m.from, m.to, m.body.kind());
                    self.out.send_copy(&key, &m, resent).await?
                }
                if let Some(slot) = local {
                    // In memory to an agent of this host (the same message, no fault layer).
                    let gen = self.out.gen;
                    let d = Delivery::Edge {
                        msg: m,
                        copy: resent,
                        gen,
                    };
                    self.links.borrow_mut().queue.push_back(Local::To(slot, d));
                }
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
                    let waiting = AgentCore::join(e, self.id, None)?;
                    self.left_core = Some(std::mem::replace(&mut self.core, waiting));
                    Ok(())
                }
                None => {
                    tracing::info!("{}: leaves the run after iteration {} (not a member of the epoch from {t})", self.me, t - 1);
                    if std::env::var_os("DSCP_FAULT_EXIT_BEFORE_FINAL_STATUS").is_some() {
                        // A test fault (docs/TESTING.md): the process dies after its last
                        // iteration, before its final status. Its last messages are given a
                        // moment to leave, as a crash a little later would.
                        tracing::warn!("{}: exiting before the final status (DSCP_FAULT_EXIT_BEFORE_FINAL_STATUS)", self.me);
                        tokio::time::sleep(std::time::Duration::from_secs(1)).await;
                        std::process::exit(9);
                    }
                    self.finish().await
                }
            };
        }
        self.left_core = None;
        if self.pending_join.take().is_some() {
            // Its first iteration as a member: theta_t is the theta it joins with (the
            // telemetry's theta_before was still the one it left with).
            self.theta_before = self.core.theta().to_vec();
        }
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

    /// The core an input goes to: a resend request for an iteration before the one it comes
    /// back at goes to the core it left with, if it holds one.
    fn core_for(&mut self, input: &AgentInput) -> &mut AgentCore {
        let old = match input {
            AgentInput::Resend { since, .. } => Some(*since),
            AgentInput::Want { want, .. } => Some(want.iteration),
            _ => None,
        };
        match (&mut self.left_core, old) {
            (Some(c), Some(t)) if t <= c.completed() => c,
            _ => &mut self.core,
        }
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
            peak_rss_mib: common::run::metrics::peak_rss_mib(),
            leaving: false,
            join: None,
            moving: None,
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
        let key = self.keys.resend(self.id);
        if self.links.borrow().local.len() > 1 {
            // The neighbours in this host hear it in memory.
            let payload = net::codec::encode_gen(&self.run, &self.me, &ask, false, self.out.gen);
            let m = Incoming {
                key: key.clone(),
                payload,
                kind: SampleKind::Put,
                source: inputs::RESEND,
            };
            self.links.borrow_mut().queue.push_back(Local::Route(m));
        }
        self.out.send(&key, &ask).await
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
        // The last boundary (a leave decided there restarts the iteration begun since), and
        // while decisions are possible the one before (an eviction may redo the iteration
        // just completed). The oldest one kept lends its buffers to the new one.
        let go = self.go.as_ref().expect("running");
        let completed = self.core.completed();
        self.saved.retain(|c| c.completed < completed);
        let keep = if go.decisions_possible { 2 } else { 1 };
        let mut old = None;
        while self.saved.len() >= keep {
            old = Some(self.saved.remove(0));
        }
        self.saved.push(self.core.checkpoint_reusing(old));
        let n = self.saved.len();
        let st = AgentState {
            run: Cow::Borrowed(&self.run),
            core: Cow::Borrowed(&self.saved[n - 1]),
            go: Cow::Borrowed(go),
            monitors: Cow::Borrowed(&self.monitors),
            rejected: self.rejected,
            duplicates: self.duplicates,
            decisions: Cow::Borrowed(&self.decisions),
            previous: (n == 2).then(|| Cow::Borrowed(&self.saved[0])),
        };
        if self.links.borrow().batch.is_some() {
            // In a host: written with the others' in one file before anything leaves.
            // (In the last encoding's buffer: its size is about this one's.)
            let mut bytes = self.encoded.take().unwrap_or_default();
            net::state::to_msgpack_into(&mut bytes, &st)
                .map_err(|e| format!("cannot encode the checkpoint of {}: {e}", self.me))?;
            self.encoded = Some(bytes);
            self.unsaved = true;
            return Ok(());
        }
        net::state::save(&self.state_path, &st, self.sync_state)
    }

    /// The env-server confirmed the end: the checkpoint is no longer needed (the host closes
    /// the session once all its agents are done).
    fn close(&mut self) -> Result<(), String> {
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
        Ok(())
    }
}

/// For the integration tests (tests/tests/it/agent_files.rs), not an API: the agent library has
/// no test harness of its own (compiling it a second time as one took 40 s of a cold build).
#[doc(hidden)]
pub mod testing {
    use super::*;
    use std::path::Path;

    /// MessagePack of a real agent's checkpoint (`agent_state`), as an agent host appends it.
    pub fn encoded_agent_state(id: usize, completed: u64) -> Vec<u8> {
        net::state::to_msgpack(&agent_state(id, completed)).expect("encodes")
    }

    /// The first bytes of an agent host's checkpoint file of `agents` agents.
    pub fn host_file_head(host: &str, agents: usize) -> Result<Vec<u8>, String> {
        crate::host::host_file_head(host, agents)
    }

    /// (id, completed) of each agent in an agent host's checkpoint file, its updates applied.
    pub fn host_file_agents(path: &Path) -> Result<Option<Vec<(usize, u64)>>, String> {
        Ok(crate::host::load_host_file(path)?.map(|h| {
            h.agents
                .iter()
                .map(|a| (a.core.id, a.core.completed))
                .collect()
        }))
    }

    /// `agent --show-checkpoint FILE`'s text.
    pub fn show_checkpoint(file: &Path) -> Result<String, String> {
        crate::host::show_checkpoint(file)
    }

    /// A real agent's checkpoint (a fresh core of the paper scenario, its `completed` set).
    fn agent_state(id: usize, completed: u64) -> AgentState<'static> {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../scenarios/paper-path-planning.json"
        );
        let spec = common::protocol::scenario::ScenarioSpec::from_file(std::path::Path::new(path))
            .unwrap();
        let setup = Arc::new(spec.build().unwrap());
        let mut core = AgentCore::new(setup.clone(), id).checkpoint();
        core.completed = completed;
        core.theta
            .iter_mut()
            .for_each(|x| *x = completed as f64 + 0.25);
        AgentState {
            run: "test".into(),
            core: Cow::Owned(core),
            go: Cow::Owned(Control {
                kind: ControlKind::Go,
                scenario_hash: setup.hash.clone(),
                start: 1,
                iterations: 10,
                monitor_every: 0,
                reason: None,
                decisions_possible: false,
                decisions: Vec::new(),
                released: Vec::new(),
                refused: Default::default(),
            }),
            monitors: Cow::Owned(Vec::new()),
            rejected: 0,
            duplicates: 0,
            decisions: Cow::Owned(Vec::new()),
            previous: None,
        }
    }
}
