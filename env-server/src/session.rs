//! The session loop: the model check, the join barrier, the episodes in lockstep, telemetry,
//! the end of the run. `Session` holds what the loop keeps between messages; its parts are
//! `session/open.rs` (the start: the checkpoint read back, the subscriptions, the model check,
//! the join barrier), `session/boundary.rs` (an episode's end: the progress line, the leave,
//! join and eviction decisions, the next episode) and `session/inputs.rs` (each message, and a
//! silence: resend requests, patience).

mod boundary;
mod inputs;
mod open;

use crate::*;
use net::retransmit::{ResendTimers, WaitSampler};

/// Everything the session loop keeps between messages.
pub(crate) struct Session {
    // What the run was started with.
    base: Arc<Setup>,
    /// The setup of the first epoch (its hash names the run's scenario).
    setup: Arc<Setup>,
    decider: Option<decide::Decider>,
    out_dir: PathBuf,
    state_path: PathBuf,
    monitor_every: u64,
    sync_state: bool,
    total: u64,
    n: usize,
    patience: Duration,
    /// The start signal (sent again to an agent that joins or restarts late).
    go: Control,
    // How it talks.
    server: Server,
    /// This env-server's liveliness token (the agents wait for it), held for the whole run.
    _token: zenoh::liveliness::LivelinessToken,
    inbox: Inbox,
    model: Option<net::model::ModelClient>,
    // The run.
    epochs: &'static EpochSetups,
    env: EnvCore,
    /// The env core at the last two boundaries (the one before is kept only while decisions
    /// are possible: a decision may redo the iteration last completed).
    last_checkpoint: EnvCheckpoint,
    previous: Option<EnvCheckpoint>,
    monitor: monitor::Monitor<'static>,
    /// Environment steps of the episodes started so far.
    steps: u64,
    /// The final statuses received, and the agents whose final status ends the run.
    statuses: BTreeMap<usize, Status>,
    expected: Vec<usize>,
    /// Leavers whose final status was given up (`give_up_statuses`): their rows of
    /// final_theta.json hold 0, and summary.json names them.
    statuses_given_up: Vec<usize>,
    /// The env core's outputs not acted on yet; `answered`: they answer a resend request.
    out: Vec<EnvOutput>,
    answered: bool,
    /// The run's last line, once every status and report is in (the stop has been sent).
    summary: Option<String>,
    // Time.
    started: Instant,
    /// Wall-clock seconds of the run before this process (from its checkpoint).
    elapsed_before: f64,
    timer: ResendTimers,
    /// The wait in progress (iteration, what) and when it began (agent hosts).
    waits: WaitSampler,
    /// The last progress, and when to ask again for what is missing.
    progress: Instant,
    next_ask: Instant,
    /// The next progress line due (every tenth of the run, and at most 2 s apart).
    next_line: u64,
    last_line_at: Instant,
}

pub(crate) async fn run(args: Args, custom: EnvFactory) -> Result<(), String> {
    let mut s = Session::open(args, custom).await?;
    loop {
        s.flush().await?;
        if !s.out.is_empty() {
            continue;
        }
        s.give_up_statuses();
        if s.summary.is_none()
            && s.statuses_missing().is_empty()
            && s.env.completed() == s.total
            && s.monitor.complete()
        {
            s.summarise().await?;
        }
        if s.summary.is_some() && s.server.members.is_empty() {
            break;
        }
        if s.evict_due().await? {
            continue;
        }
        // A message the fault layer held back goes out once this burst is over (it arrives
        // after the ones sent behind it).
        s.server.out.release_held().await?;
        if !s.next_input().await? {
            break;
        }
    }
    s.finish().await
}

impl Session {
    /// The agents whose final status ends the run and has not come yet.
    fn statuses_missing(&self) -> Vec<usize> {
        self.expected
            .iter()
            .copied()
            .filter(|i| !self.statuses.contains_key(i) && !self.statuses_given_up.contains(i))
            .collect()
    }

    /// Seconds of the run so far (before this process too).
    fn wall(&self) -> f64 {
        self.elapsed_before + self.started.elapsed().as_secs_f64()
    }

    /// Writes the checkpoint (atomically): the env core at the last boundary (and the one
    /// before), the telemetry, the decisions; `wall`: the run's seconds so far.
    fn save(&self, wall: f64) -> Result<(), String> {
        let st = EnvState {
            run: self.server.run.clone(),
            scenario_hash: self.setup.hash.clone(),
            monitor_every: self.monitor_every,
            env: self.last_checkpoint.clone(),
            monitor: self.monitor.state(),
            steps: self.steps,
            rejected: self.server.rejected,
            duplicates: self.server.duplicates,
            elapsed_s: wall,
            decisions: self.server.decisions.clone(),
            previous: self.previous.clone(),
            statuses: self.statuses.clone(),
        };
        net::state::save(&self.state_path, &st, self.sync_state)
    }

    /// Acts on the env core's outputs: a finished episode made durable first, then the
    /// observations (one batch per agent host, in the order of sends), the episode's end, the
    /// dropped inputs and the served model's questions. What they lead to (the next episode's
    /// first observations, the model's answers) is in `out` afterwards.
    async fn flush(&mut self) -> Result<(), String> {
        // A finished episode is durable before its last observations leave.
        if let Some(t) = self.out.iter().find_map(|o| match o {
            EnvOutput::Done(t) => Some(*t),
            _ => None,
        }) {
            if let Some(g) = self.env.last_return() {
                self.monitor.add_return(t, g);
            }
            self.monitor.episode_done(t, self.wall())?;
            let now = self.env.checkpoint();
            if self.decider.is_some() {
                self.previous = Some(std::mem::replace(&mut self.last_checkpoint, now));
            } else {
                self.last_checkpoint = now;
            }
            self.save(self.wall())?;
        }
        // The observations for the agents of a host go in one message per host, sent before
        // anything else of the burst that follows them (the order of sends is kept).
        let answered = self.answered;
        let mut batches: BTreeMap<String, Vec<(usize, Observation)>> = BTreeMap::new();
        for o in std::mem::take(&mut self.out) {
            if !matches!(o, EnvOutput::Observe { .. }) {
                self.server.send_batches(&mut batches, answered).await?;
            }
            match o {
                EnvOutput::Observe { to, obs } => match self.server.host_of.get(&to) {
                    // (The host's name is cloned once per batch, not per observation.)
                    Some(h) => match batches.get_mut(h) {
                        Some(b) => b.push((to, obs)),
                        None => {
                            batches.insert(h.clone(), vec![(to, obs)]);
                        }
                    },
                    None => {
                        let key = self.server.keys.obs(to);
                        self.server.out.send_copy(&key, &obs, answered).await?
                    }
                },
                EnvOutput::Done(t) => self.episode_done(t).await?,
                EnvOutput::Dropped { kind, reason } => self.server.note_drop(kind, &reason),
                EnvOutput::Ask(q) => {
                    let m = self.model.as_mut().expect("only a served environment asks");
                    let answer = match m.ask(&q).await {
                        Ok(r) => self.env.handle(EnvInput::Answer(r), &mut self.out),
                        Err(e) => Err(e),
                    };
                    if let Err(e) = answer {
                        return self.server.abort(e).await;
                    }
                }
            }
        }
        self.server.send_batches(&mut batches, answered).await?;
        self.answered = false;
        Ok(())
    }

    /// Every final status and telemetry report is in: the summary line, and the stop.
    async fn summarise(&mut self) -> Result<(), String> {
        let agent_rejected: u64 = self.statuses.values().map(|s| s.dropped).sum();
        let agent_duplicates: u64 = self.statuses.values().map(|s| s.duplicates).sum();
        let line = self.monitor.finish(
            &self.statuses,
            self.wall(),
            self.server.rejected + agent_rejected,
            self.server.duplicates + agent_duplicates,
            self.steps,
            &self.statuses_given_up,
        )?;
        self.server.stop(&self.go).await?;
        self.summary = Some(line);
        self.progress = Instant::now();
        Ok(())
    }

    /// The end of a run whose agents have left (or not within --patience of the stop).
    async fn finish(self) -> Result<(), String> {
        // Only now: a restart before the agents have left must find the finished run, not
        // start a new one over its results.
        net::state::remove(&self.state_path)?;
        let server = self.server;
        println!("{}", self.summary.expect("the loop ends after the summary"));
        println!("env-server: {}", net::session::published_line());
        if let Some(f) = server.out.fault_summary() {
            println!(
                "env-server: {f}; resend requests: {} targeted, {} for everything; resend timer: {}",
                server.asks[0],
                server.asks[1],
                self.timer.describe()
            );
        } else if server.asks != [0, 0] {
            println!(
                "env-server: resend requests: {} targeted, {} for everything; resend timer: {}",
                server.asks[0],
                server.asks[1],
                self.timer.describe()
            );
        }
        if let Some(m) = &self.model {
            println!(
                "env-server: served model: {} questions answered, {:.0} us each on average; {} episodes asked again of a restarted model",
                m.answered,
                m.waited.as_secs_f64() * 1e6 / m.answered.max(1) as f64,
                m.replays
            );
        }
        if server.rejoins > 0 {
            println!(
                "env-server: {} agent restarts during the run",
                server.rejoins
            );
        }
        let _ = server.out.session.close().await;
        Ok(())
    }
}

/// The agents whose final status ends the run: every id that is a member in some iteration
/// of 1..=total (under a schedule, one that joins later has none to send) and not evicted.
fn expected_of(epochs: &EpochSetups, total: u64, server: &Server) -> Vec<usize> {
    (0..epochs.universe())
        .filter(|&i| epochs.last_iteration(i, total).is_some() && !server.evicted.contains(&i))
        .collect()
}

/// Starts episode t under the epoch it belongs to (switching at a boundary).
fn start_episode(
    env: &mut EnvCore,
    epochs: &EpochSetups,
    t: u64,
    out: &mut Vec<EnvOutput>,
) -> Result<(), String> {
    if let Some(next) = epochs.beginning_at(t) {
        if !Arc::ptr_eq(env.setup(), next) {
            env.switch_epoch(next.clone())?;
            println!(
                "env-server: iteration {t} begins a new epoch: {} members, {} edges",
                next.n_members(),
                next.graph.edges().len()
            );
        }
    }
    env.handle(EnvInput::Start(t), out)
}

/// What to ask the agents for after a silence: the episode in progress, and any telemetry
/// report still missing.
fn resend_since(env: &EnvCore, monitor: &monitor::Monitor) -> u64 {
    let next = env.completed() + 1;
    monitor
        .first_missing(env.completed())
        .map_or(next, |m| m.min(next))
}
