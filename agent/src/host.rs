//! The process around the agent cores: one Zenoh session and one event loop for the agents
//! this process runs, one (`--id i`) or many (`--ids 0-249`, an agent host).
//!
//! Each agent keeps its own shell (`Agent`: core, checkpoint file, resend timer, membership
//! decisions), driven exactly as a process of its own would drive it; what the host adds is
//! the routing. A sample off Zenoh goes to the agents it concerns (an edge message to its
//! receiver, `ctl/*` and the env's requests to all, a neighbour's resend request to the
//! agents that neighbour it, an `ObsBatch` split into its observations); an edge message
//! between two agents of the host goes in memory (`Links::queue`), with the envelope's copy
//! flag and generation, so the cores see the same inputs as over the network; the actions of
//! one burst go to the env-server in one `ActBatch`. Nothing here changes what a core
//! computes: a host ends bit-identical to one process per agent (tested).

use crate::inputs::{CTL, EDGE, ENV_ALIVE, OBS, RESEND};
use crate::Agent;
use common::protocol::agent::{AgentInput, AgentOutput};
use common::protocol::wire::{ActBatch, Control, ControlKind, HostedAction, ObsBatch, Resend};
use common::protocol::wire::{Peer, Want, Wanted};
use net::codec::{agent_name, decode, decode_gen, host_name};
use net::retransmit::{ResendTimers, WaitSampler};
use net::session::{Inbox, Incoming, Publishers};
use std::cell::RefCell;
use std::collections::{HashMap, HashSet, VecDeque};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::delivery::Delivery;

mod checkpoint;
mod route;
mod setup;
pub(crate) use checkpoint::{host_file_head, load_host_file, show_checkpoint, HostFile};
pub(crate) use setup::run;

/// The observations of a host, one batch per burst.
pub(crate) const OBS_HOST: usize = 5;

/// An in-memory delivery waiting: to one agent, or a resend request to route like a sample.
pub(crate) enum Local {
    To(usize, Delivery),
    Route(Incoming),
}

/// What the agents of one process share.
#[derive(Default)]
pub(crate) struct Links {
    /// Agent id -> its slot in this process.
    pub local: HashMap<usize, usize>,
    pub queue: VecDeque<Local>,
    /// The host's name, when its env messages go in batches.
    pub batch: Option<String>,
    /// The actions of this burst, for the host's batch, and the copies sent on request.
    pub acts: Vec<HostedAction>,
    pub copies: Vec<HostedAction>,
    pub publish_internal: bool,
}

/// One agent and the state of its wait (what a process of its own keeps on its stack).
struct Slot {
    agent: Agent,
    out: Vec<AgentOutput>,
    /// The outputs in `out` answer a resend request.
    answered: bool,
    progress: Instant,
    next_ask: Instant,
    timer: ResendTimers,
    /// The agents this one neighbours in some epoch (their resend requests concern it).
    neighbours: Vec<usize>,
    closed: bool,
    /// The last completed iteration whose checkpoint was taken (in a host the outputs that
    /// follow it wait for the host's file), with the agent's `rewinds` then: an iteration
    /// redone after a decision is saved and reported again.
    saved_done: Option<(u64, u64)>,
    /// In a host: the wait in progress, for sampling `timer` once per wait.
    waits: WaitSampler,
}

impl Slot {
    fn deadline(&self, patience: Duration) -> Instant {
        self.next_ask.min(self.progress + patience)
    }
}

struct Host {
    slots: Vec<Slot>,
    inbox: Inbox,
    session: zenoh::Session,
    /// The declared publisher of the host's action batches.
    publishers: Publishers,
    keys: net::Keys,
    run: String,
    hash: String,
    links: Rc<RefCell<Links>>,
    /// Agent id l -> the slots of the agents that neighbour l.
    hearers: HashMap<usize, Vec<usize>>,
    subscribed: HashSet<String>,
    /// Slots with outputs to publish or checks to make.
    dirty: VecDeque<usize>,
    patience: Duration,
    terminated: Arc<AtomicBool>,
    /// `--ids`: errors and log lines name the agent.
    hosted: bool,
    /// The agents not done yet.
    open: usize,
    /// Some agent may have inputs to feed again (`Agent::replay`).
    replays: bool,
    /// A host's checkpoint: its agents' in one file, written once per burst in which any
    /// completed an iteration, before anything of theirs leaves (`parked` wait for it).
    host_file: Option<HostFile>,
    parked: Vec<usize>,
    parked_since: Option<Instant>,
    /// The host's requests for its agents' observations (`resend/host/<h>`).
    env_asks: u64,
    /// A host's own wait (`--ids`): an agent of a busy host waits for its turn as much as for
    /// the network, so its own timer alone would ask again for messages that are on their way.
    /// An agent asks only once its own timeout has passed and the whole host has taken no
    /// input that made progress for the host's timeout (measured over the host's gaps).
    quiet: Quiet,
}

/// The host's silence: since when it has waited with nothing to do (None: busy), and the
/// timer of those waits (each sample: from the start of a wait to the input that ended it
/// with progress; the gaps between inputs of one burst are not waits).
struct Quiet {
    idle: Option<Instant>,
    timer: ResendTimers,
}

impl Host {
    /// The subscriptions of this process: one agent as always (its observations, its edges,
    /// the resend requests of its neighbours); a host its batch key, the edges into its agents
    /// that neighbour another process, and the resend requests of those other agents.
    async fn subscribe_all(&mut self) -> Result<(), String> {
        let keys = self.keys.clone();
        let batch = self.links.borrow().batch.clone();
        match batch {
            Some(host) => self.subscribe(keys.obs_host(&host), OBS_HOST).await?,
            None => {
                self.subscribe(keys.obs(self.slots[0].agent.id), OBS)
                    .await?
            }
        };
        for k in 0..self.slots.len() {
            self.track_neighbours(k).await?;
        }
        self.subscribe(keys.ctl_all(), CTL).await?;
        self.subscribe(keys.resend_env(), RESEND).await?;
        self.inbox
            .watch_liveliness(
                &self.session,
                &format!("{}/alive/env/**", keys.base()),
                ENV_ALIVE,
            )
            .await
    }

    async fn subscribe(&mut self, key: String, source: usize) -> Result<(), String> {
        if self.subscribed.insert(key.clone()) {
            self.inbox.subscribe(&self.session, &key, source).await?;
        }
        Ok(())
    }

    /// Slot k's neighbours (in some epoch): it hears their resend requests, and its edges
    /// come over Zenoh from those in other processes.
    async fn track_neighbours(&mut self, k: usize) -> Result<(), String> {
        let id = self.slots[k].agent.id;
        let mut ever = self.slots[k].agent.epochs.neighbours_ever(id);
        ever.extend(self.slots[k].neighbours.iter().copied());
        ever.sort_unstable();
        ever.dedup();
        self.slots[k].neighbours = ever.clone();
        let remote: Vec<usize> = {
            let links = self.links.borrow();
            ever.iter()
                .copied()
                .filter(|l| !links.local.contains_key(l))
                .collect()
        };
        for &l in &ever {
            let hearers = self.hearers.entry(l).or_default();
            if !hearers.contains(&k) {
                hearers.push(k);
            }
        }
        // One agent alone always hears its edges over Zenoh (a neighbour may join later).
        if !remote.is_empty() || !self.hosted {
            self.subscribe(self.keys.edges_into(id), EDGE).await?;
        }
        for l in remote {
            self.subscribe(self.keys.resend(l), RESEND).await?;
        }
        Ok(())
    }

    /// Before the start: early inputs are filed with the cores of the agents that wait for
    /// `go` (a resumed agent keeps its own for later); then each of them gets `go`. False:
    /// the env-server says these agents left the run on request and were released (a process
    /// restarted after the one that left had removed its checkpoint): nothing to do.
    async fn wait_for_go(&mut self, join: Duration) -> Result<bool, String> {
        let deadline = Instant::now() + join;
        loop {
            let Some(m) = self.inbox.next_before(deadline).await else {
                return Err(format!(
                    "the env-server did not start run `{}` within {join:?}",
                    self.run
                ));
            };
            if m.source == CTL {
                let c = match decode::<Control>(&m.key, &m.payload, &self.run, "env") {
                    Ok(c) => c,
                    Err(e) => {
                        self.slots[0].agent.reject(&e);
                        continue;
                    }
                };
                return match c.kind {
                    ControlKind::Go if c.scenario_hash != self.hash => Err(format!(
                        "the env-server runs scenario hash {}, this agent {}",
                        c.scenario_hash, self.hash
                    )),
                    ControlKind::Go => {
                        for s in self.slots.iter_mut().filter(|s| s.agent.go.is_none()) {
                            s.agent.go = Some(c.clone());
                            // The first checkpoint: a crash before iteration 1 ends restarts
                            // without `go`.
                            s.agent.save_state()?;
                        }
                        Ok(true)
                    }
                    ControlKind::Abort => Err(format!(
                        "the env-server aborted the run before it started: {}",
                        c.reason.unwrap_or_default()
                    )),
                    ControlKind::Stop => Err("the env-server stopped the run before it started (a finished run of the same name?)".into()),
                    // Decisions come after the start, but the env-server tells a process
                    // of an agent out of the run for good so when its token appears.
                    ControlKind::Members => match self.out_for_good(&c) {
                        Some(result) => result,
                        None => continue,
                    },
                };
            }
            for (k, d) in self.route(m) {
                let hash = self.hash.clone();
                let agent = &mut self.slots[k].agent;
                if agent.go.is_some() {
                    agent.replay.push_back(d);
                    continue;
                }
                if let Some(input) = agent.input(d, &hash).await? {
                    let mut out = Vec::new();
                    agent
                        .core
                        .handle(input, &mut out)
                        .map_err(|e| e.to_string())?;
                    for o in out {
                        if let AgentOutput::Dropped { kind, reason } = o {
                            agent.note_drop(kind, &reason);
                        }
                    }
                }
            }
            // (What the early inputs sent in memory waits for the start.)
        }
    }

    /// Whether the agents of this process are out of the run for good, by the decisions of
    /// `c`: evicted (an error: a comeback is refused), or all left on request and released
    /// (Ok(false): nothing to do).
    fn out_for_good(&self, c: &Control) -> Option<Result<bool, String>> {
        let ids: Vec<usize> = self.slots.iter().map(|s| s.agent.id).collect();
        let who = match self.hosted {
            true => format!("agents {ids:?}"),
            false => format!("agent {}", ids[0]),
        };
        if let Some(d) = c
            .decisions
            .iter()
            .find(|d| !d.requested && d.leave.iter().any(|i| ids.contains(i)))
        {
            return Some(Err(format!(
                "the env-server removed {who} from run `{}` at iteration {} ({}); a comeback under this id is refused",
                self.run,
                d.at,
                d.cause
            )));
        }
        ids.iter().all(|i| c.released.contains(i)).then(|| {
            tracing::info!(
                "{who}: left run `{}` on request and released by the env-server; nothing to do (the process that left removed its checkpoint)",
                self.run
            );
            Ok(false)
        })
    }

    /// Slot k after the set-up: begins its next iteration, or waits to join, or is done.
    async fn start(&mut self, k: usize) -> Result<(), String> {
        let s = &mut self.slots[k];
        let agent = &mut s.agent;
        agent.theta_before = agent.core.theta().to_vec();
        let last = agent.go.as_ref().expect("set").iterations;
        if agent.pending_join.is_some_and(|f| f > last) {
            // Its first epoch begins after this run's last iteration: a member never, it waits
            // for the stop (the env-server expects no status from it).
            tracing::info!(
                "agent {}: joins at iteration {}, after this run's last ({last}): idle until the end",
                agent.id,
                agent.pending_join.unwrap_or(0)
            );
            agent.finished = true;
        } else if agent.pending_join.is_some() {
            // Joining later: the first input of that iteration starts it.
        } else if agent.core.completed() < last {
            let next = agent.core.completed() + 1;
            agent.begin(next, &mut s.out).await?;
        } else {
            agent.finish().await?;
        }
        let now = Instant::now();
        s.progress = now;
        s.timer.waiting_for(s.agent.core.wanted().as_ref());
        s.next_ask = now + s.timer.timeout();
        self.dirty.push_back(k);
        Ok(())
    }

    async fn event_loop(&mut self) -> Result<(), String> {
        loop {
            while let Some(k) = self.dirty.pop_front() {
                self.flush(k).await?;
            }
            if self.open == 0 {
                // The run is over: the checkpoints are no longer needed.
                if let Some(file) = &self.host_file {
                    net::state::remove(&file.path)?;
                    tracing::info!(
                        "agent host: {} agents done; {} host checkpoints written ({:.1} MB), {} of them appended updates; {} requests for the agents' observations; {}",
                        self.slots.len(),
                        file.writes,
                        file.bytes as f64 / 1e6,
                        file.appends,
                        self.env_asks,
                        net::session::published_line()
                    );
                }
                return Ok(());
            }
            let next = self.links.borrow_mut().queue.pop_front();
            match next {
                Some(Local::To(k, d)) => {
                    self.deliver(k, d).await?;
                    continue;
                }
                Some(Local::Route(m)) => {
                    for (k, d) in self.route(m) {
                        self.deliver(k, d).await?;
                    }
                    continue;
                }
                None => {}
            }
            // Everything of this burst is done: the checkpoints of the agents that completed
            // an iteration are durable (one file), then what they hold back goes out.
            // (Written when nothing else is ready to take, so that the agents completing an
            // iteration in several bursts share a write.)
            if !self.parked.is_empty() {
                // (At most a few ms: a host that keeps receiving must not hold them forever.)
                let since = *self.parked_since.get_or_insert_with(Instant::now);
                let fresh = since.elapsed() < Duration::from_millis(5);
                if let Some(m) = fresh.then(|| self.inbox.rx.try_recv().ok()).flatten() {
                    for (k, d) in self.route(m) {
                        self.links.borrow_mut().queue.push_back(Local::To(k, d));
                    }
                    continue;
                }
                self.save_host()?;
                self.parked_since = None;
                self.dirty.extend(std::mem::take(&mut self.parked));
                continue;
            }
            // The host's actions go in one message.
            self.send_acts().await?;
            if self.replays {
                match self.slots.iter().position(|s| !s.agent.replay.is_empty()) {
                    Some(k) => {
                        let d = self.slots[k].agent.replay.pop_front().expect("not empty");
                        self.deliver(k, d).await?;
                        continue;
                    }
                    None => self.replays = false,
                }
            }
            if self.hosted && self.quiet.idle.is_none() {
                self.quiet.idle = Some(Instant::now());
            }
            let deadline = self.deadline();
            match self.inbox.next_before(deadline).await {
                Some(m) => {
                    for (k, d) in self.route(m) {
                        // (A batch's observations go through the queue, in order.)
                        self.links.borrow_mut().queue.push_back(Local::To(k, d));
                    }
                }
                // A wait runs out only when nothing is left to take: what an agent of a busy
                // host waits for may be in the queue behind the others' messages.
                None => self.timeouts(Instant::now()).await?,
            }
        }
    }

    /// The host's actions of this burst, in one `ActBatch` (and the copies in another).
    async fn send_acts(&mut self) -> Result<(), String> {
        let (host, batches) = {
            let mut links = self.links.borrow_mut();
            if links.acts.is_empty() && links.copies.is_empty() {
                return Ok(());
            }
            let host = links.batch.clone().expect("batched");
            let acts = std::mem::take(&mut links.acts);
            let copies = std::mem::take(&mut links.copies);
            (host, [(acts, false), (copies, true)])
        };
        let key = self.keys.act_host(&host);
        for (acts, resent) in batches.into_iter().filter(|(a, _)| !a.is_empty()) {
            let from = host_name(&host);
            let payload = net::codec::encode_gen(&self.run, &from, &ActBatch { acts }, resent, 0);
            self.publishers.put(&self.session, &key, payload).await?;
        }
        Ok(())
    }

    /// One delivery to slot k: the core's input, and what follows from it (what a process of
    /// one agent does with each message it takes).
    async fn deliver(&mut self, k: usize, d: Delivery) -> Result<(), String> {
        if self.slots[k].closed {
            return Ok(());
        }
        let s = &mut self.slots[k];
        // (Named only if the core drops it.)
        let label = match &d {
            Delivery::Wire(m) => Label::Key(m.key.clone()),
            Delivery::Edge { msg, .. } => Label::Edge(msg.from, msg.to, msg.body.kind()),
            Delivery::Obs { obs, .. } => Label::Obs(s.agent.id, obs.step),
            Delivery::Resend { to, .. } => Label::Resend(*to),
        };
        let input = s
            .agent
            .input(d, &self.hash)
            .await
            .map_err(|e| self.name(k, e))?;
        let s = &mut self.slots[k];
        if let Some(decisions) = s.agent.announced.take() {
            self.replays = true;
            s.agent
                .apply(decisions, &mut s.out)
                .await
                .map_err(|e| self.name(k, e))?;
            // A new agent may neighbour this one: its resend requests concern us.
            self.track_neighbours(k).await?;
            let s = &mut self.slots[k];
            s.progress = Instant::now();
            s.timer.waiting_for(s.agent.core.wanted().as_ref());
            s.next_ask = s.progress + s.timer.timeout();
        }
        let s = &mut self.slots[k];
        if let Some(input) = input {
            // Progress: an input the core took (answering a peer's resend request is not:
            // peers that wait on each other must not keep each other waiting forever).
            let answer = matches!(input, AgentInput::Resend { .. } | AgentInput::Want { .. });
            s.answered = answer;
            let iteration = input.iteration();
            let before = s.out.len();
            s.agent
                .core_for(&input)
                .handle(input, &mut s.out)
                .map_err(|e| e.to_string())?;
            // A joining agent starts with the first input of its first iteration (filed
            // early by the core: the others have begun it).
            if let (Some(f), Some(t)) = (s.agent.pending_join, iteration) {
                if t == f && s.agent.core.is_idle() {
                    s.agent.begin(f, &mut s.out).await?;
                }
            }
            // Rejections of this input are logged with its key (later ones, of inputs filed
            // early, name the sender and kind).
            let mut dropped = false;
            for o in s.out[before..].iter_mut() {
                if let AgentOutput::Dropped { reason, .. } = o {
                    *reason = format!("key {}: {reason}", label.name(&self.keys));
                    dropped = true;
                }
            }
            if !answer && !dropped {
                let now = Instant::now();
                let want = s.agent.core.wanted();
                let wait = want.as_ref().map(|w| (w.iteration, w.what));
                s.waits.progress(
                    &mut s.timer,
                    self.hosted,
                    now,
                    s.progress,
                    wait,
                    s.agent.copy,
                );
                s.timer.waiting_for(want.as_ref());
                s.progress = now;
                s.next_ask = now + s.timer.timeout();
                if let Some(t) = self.quiet.idle.take() {
                    self.quiet.timer.progress(now - t, s.agent.copy);
                }
            }
        }
        self.dirty.push_back(k);
        Ok(())
    }

    /// Publishes what slot k's core gave (a finished iteration is durable before anything of
    /// the next one leaves), then the checks that follow a burst.
    async fn flush(&mut self, k: usize) -> Result<(), String> {
        let terminated = self.terminated.load(Ordering::SeqCst);
        let open = &mut self.open;
        let s = &mut self.slots[k];
        if s.closed {
            return Ok(());
        }
        let parked = &mut self.parked;
        let result: Result<(), String> = async {
            while !s.out.is_empty() {
                let done = s.out.iter().find_map(|o| match o {
                    AgentOutput::Done(t) => Some((s.agent.rewinds, *t)),
                    _ => None,
                });
                if done.is_some() && done != s.saved_done {
                    s.agent.save_state_with_report(&s.out)?;
                    s.saved_done = done;
                }
                if s.agent.unsaved {
                    // In a host: once the host's file holds this checkpoint.
                    parked.push(k);
                    return Ok(());
                }
                let mut more = Vec::new();
                for o in std::mem::take(&mut s.out) {
                    s.agent.publish(o, &mut more, s.answered).await?;
                }
                s.answered = false;
                s.out = more;
            }
            let agent = &mut s.agent;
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
                    s.timer.describe()
                );
                s.closed = true;
                *open -= 1;
                return agent.close();
            }
            // A message the fault layer held back goes out once this burst is over (it
            // arrives after the ones sent behind it).
            agent.out.release_held().await?;
            let due = agent.leave_at.is_some_and(|t| agent.core.completed() >= t);
            if (due || terminated) && !agent.asked_to_leave {
                agent.ask_to_leave().await?;
            }
            if agent
                .move_at
                .as_ref()
                .is_some_and(|(t, _)| agent.core.completed() >= *t)
            {
                agent.ask_to_move().await?;
            }
            Ok(())
        }
        .await;
        result.map_err(|e| self.name(k, e))
    }

    /// When the next wait runs out: the earliest agent's; in a host not before the host has
    /// been quiet for its timeout (but every agent's patience holds).
    fn deadline(&self) -> Instant {
        let running = || self.slots.iter().filter(|s| !s.closed);
        let first = running()
            .map(|s| s.deadline(self.patience))
            .min()
            .expect("an agent is running");
        if !self.hosted {
            return first;
        }
        let patience = running()
            .map(|s| s.progress + self.patience)
            .min()
            .expect("an agent is running");
        let idle = self.quiet.idle.unwrap_or_else(Instant::now);
        first.max(idle + self.quiet.timer.timeout()).min(patience)
    }

    /// The slots whose wait has run out: ask again for what is missing, or give up.
    async fn timeouts(&mut self, now: Instant) -> Result<(), String> {
        let quiet = !self.hosted
            || self
                .quiet
                .idle
                .is_some_and(|t| now >= t + self.quiet.timer.timeout());
        let mut asked = false;
        let batched = self.links.borrow().batch.is_some();
        let mut env_ask: Option<(Resend, u32)> = None;
        for k in 0..self.slots.len() {
            let s = &mut self.slots[k];
            if s.closed || now < s.deadline(self.patience) {
                continue;
            }
            let agent = &mut s.agent;
            // Not a member now (gone for good, or joining later): nothing to wait for but the
            // env-server, as long as it is there.
            if (agent.pending_join.is_some() || agent.left()) && agent.env_alive && !agent.stopped {
                s.progress = now;
                s.next_ask = now + self.patience;
                // A live joiner's first iteration began at its admission: if its first input
                // has not come (it was sent before this process subscribed: restarted after
                // its admission), it asks the env for it.
                if let Some(f) = agent.pending_join.filter(|_| agent.live_join) {
                    let first = Want {
                        iteration: f,
                        what: Wanted::Observation { step: 0 },
                        from: Vec::new(),
                    };
                    agent.request_resend(Some(first)).await?;
                    s.timer.backed_off();
                    s.next_ask = Instant::now() + s.timer.timeout();
                    asked = true;
                }
                continue;
            }
            if now >= s.progress + self.patience {
                let what = if agent.finished {
                    "the env-server to confirm the end of the run".to_string()
                } else {
                    agent.core.waiting_for()
                };
                let e = format!("waited {:?} without progress for {what}", self.patience);
                return Err(self.name(k, e));
            }
            if !quiet {
                continue; // (the host is still busy: what it waits for may be on its way)
            }
            // The one message missing, unless the wait has reached --resend-after.
            let want = agent.core.wanted().filter(|_| !s.timer.at_bound());
            match want {
                // In a host whose observations come in batches: the host asks once for the
                // observations of all its agents (below), not each agent for its own.
                Some(w) if batched && matches!(w.what, Wanted::Observation { .. }) => {
                    let first = env_ask.as_ref().and_then(|(a, _)| a.want.as_ref());
                    if first.is_none_or(|f| (w.iteration, step_of(&w)) < (f.iteration, step_of(f)))
                    {
                        let ask = Resend {
                            since: agent.core.completed() + 1,
                            want: Some(w),
                        };
                        env_ask = Some((ask, agent.out.gen));
                    }
                }
                // Done, waiting for the env-server to confirm the end: one request of the
                // host's says so for all of them.
                None if batched && agent.finished => {
                    if env_ask.is_none() {
                        let ask = Resend {
                            since: agent.core.completed() + 1,
                            want: None,
                        };
                        env_ask = Some((ask, agent.out.gen));
                    }
                }
                want => agent.request_resend(want).await?,
            }
            s.timer.backed_off();
            s.next_ask = Instant::now() + s.timer.timeout();
            self.dirty.push_back(k);
            asked = true;
        }
        if let Some((ask, gen)) = env_ask {
            let host = self.links.borrow().batch.clone().expect("batched");
            tracing::debug!("agent host {host}: asking again for {ask}");
            self.env_asks += 1;
            let payload = net::codec::encode_gen(&self.run, &host_name(&host), &ask, false, gen);
            let key = self.keys.resend_host(&host);
            self.publishers.put(&self.session, &key, payload).await?;
        }
        if asked && self.hosted {
            self.quiet.timer.backed_off();
        }
        Ok(())
    }

    /// An error of slot k: in a host, it names the agent.
    fn name(&self, k: usize, e: String) -> String {
        match self.hosted {
            true => format!("agent {}: {e}", self.slots[k].agent.id),
            false => e,
        }
    }
}

/// What a delivery is, for a log line (formatted only when one is written).
enum Label {
    Key(String),
    Edge(usize, usize, &'static str),
    Obs(usize, u64),
    Resend(Peer),
}

impl Label {
    fn name(&self, keys: &net::Keys) -> String {
        match self {
            Label::Key(k) => k.clone(),
            Label::Edge(from, to, kind) => format!("{} (in memory)", keys.edge(*from, *to, kind)),
            Label::Obs(i, step) => format!(
                "{} (observation of step {step} in a host batch)",
                keys.obs(*i)
            ),
            Label::Resend(Peer::Env) => keys.resend_env(),
            Label::Resend(Peer::Agent(l)) => keys.resend(*l),
        }
    }
}

/// The step of an observation asked for (0 for anything else).
fn step_of(w: &common::protocol::wire::Want) -> u64 {
    match w.what {
        Wanted::Observation { step } => step,
        _ => 0,
    }
}
