//! Setting up a process of agents: the checkpoints (a host's file, or each agent's own), one
//! shell per agent, the subscriptions and liveliness tokens, a new agent's admission, the
//! resumed or fresh start; then the event loop of `host.rs` runs to the end.

use super::{load_host_file, Host, HostFile, Links, Quiet, Slot};
use crate::delivery::Delivery;
use crate::{check_state, Agent, AgentState, Args};
use common::model::placement::{format_ids, parse_ids};
use common::model::rng::Who;
use common::protocol::agent::AgentCore;
use common::protocol::scenario::EnvFactory;
use net::codec::agent_name;
use net::session::{Inbox, Outbox, Publishers};
use std::borrow::Cow;
use std::cell::RefCell;
use std::collections::{HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub(crate) async fn run(args: Args, custom: EnvFactory) -> Result<(), String> {
    let base = Arc::new(args.common.setup_with(custom)?);
    args.common.faults.check()?;
    args.recovery.check()?;
    let ids = match (&args.id, &args.ids) {
        (Some(i), None) => vec![*i],
        (None, Some(list)) => parse_ids(list).map_err(|e| format!("--ids: {e}"))?,
        _ => return Err("give --id I (one agent) or --ids LIST (an agent host)".into()),
    };
    let hosted = args.ids.is_some();
    if hosted && (args.join || args.initial_theta.is_some()) {
        return Err("--join is for a new agent in a process of its own (--id), not for an agent host (--ids)".into());
    }
    if hosted && args.move_at.is_some() {
        return Err("--move-at is for an agent in a process of its own (--id): an agent host's agents would all ask for the same neighbours".into());
    }
    if args.join && args.move_at.is_some() {
        return Err("--move-at is for a member; a new agent (--join) names its neighbours with --neighbours".into());
    }
    let host = args.host_name.clone().unwrap_or(format!("h{}", ids[0]));
    net::keys::check_host_name(&host)?;
    let keys = args.common.keys()?;
    let run_name = args.common.net.run.clone();
    let state_dir = PathBuf::from("results").join(&run_name).join("state");
    let state_of = |id: usize| match (&args.state.state, hosted) {
        (Some(p), false) => p.clone(),
        (Some(dir), true) => dir.join(format!("agent-{id}.json")),
        (None, _) => state_dir.join(format!("agent-{id}.json")),
    };
    // Every agent's checkpoint, checked before anything joins the network: a host's file
    // (its agents' together), or the agents' own (from processes of their own before).
    let host_file = args
        .state
        .state
        .clone()
        .unwrap_or(state_dir.clone())
        .join(format!("host-{host}.msgpack"));
    let mut in_host: HashMap<usize, AgentState> = HashMap::new();
    if hosted && !args.state.fresh {
        if let Some(h) = load_host_file(&host_file)? {
            let p = host_file.display();
            if h.host != host {
                return Err(format!(
                    "checkpoint {p}: field `host` is `{}`, this host is `{host}`",
                    h.host
                ));
            }
            for st in h.agents {
                if !ids.contains(&st.core.id) {
                    return Err(format!("checkpoint {p}: it holds agent {}, which this host (--ids {}) does not run: restart the host with the ids it had, or --fresh", st.core.id, format_ids(&ids)));
                }
                in_host.insert(st.core.id, st);
            }
        }
    }
    // (the agent's own file, its checkpoint if any, and the file it came from)
    let mut states: Vec<(PathBuf, Option<AgentState>, PathBuf)> = Vec::with_capacity(ids.len());
    for &id in &ids {
        let path = state_of(id);
        let (found, from) = match (args.state.fresh, in_host.remove(&id)) {
            (true, _) => (None, path.clone()),
            (false, Some(st)) => (Some(st), host_file.clone()),
            (false, None) => (net::state::load::<AgentState>(&path)?, path.clone()),
        };
        if let Some(st) = &found {
            check_state(st, &from, id, &run_name, &base.hash)?;
        }
        states.push((path, found, from));
    }
    let joining = args.join && states[0].1.is_none();
    let n = base.n();
    // An id beyond the scenario's is a new agent's: joining, or admitted before and restarted
    // (its checkpoint's decisions make it a member).
    let unknown = ids
        .iter()
        .zip(&states)
        .find(|(&id, (_, st, _))| id >= n && st.is_none());
    if let Some((&id, _)) = unknown {
        if !joining {
            return Err(format!(
                "agent id {id} is out of range: the scenario has {n} agents (ids 0..={}); a new agent joins a running deployment with --join --neighbours",
                n - 1
            ));
        }
    }
    if joining && args.neighbours.is_empty() {
        return Err("--join needs --neighbours (at least one member to connect to)".into());
    }
    let initial_theta = match &args.initial_theta {
        Some(f) => crate::join::read_theta(f, args.initial_theta_row, base.dim())?,
        None => Vec::new(),
    };
    let config = args.common.net.zenoh_config_patient(
        net::args::Mode::Client,
        &[],
        &["tcp/127.0.0.1:7447"],
        args.recovery.patience,
    )?;
    let join = Duration::from_secs_f64(args.join_timeout);
    let session = net::session::open(config, join).await?;
    let links = Rc::new(RefCell::new(Links {
        local: ids.iter().enumerate().map(|(k, &i)| (i, k)).collect(),
        batch: hosted.then(|| host.clone()),
        publish_internal: args.publish_internal,
        ..Links::default()
    }));
    let mut h = Host {
        slots: Vec::with_capacity(ids.len()),
        inbox: Inbox::default(),
        session: session.clone(),
        publishers: Publishers::default(),
        keys: keys.clone(),
        run: run_name.clone(),
        hash: base.hash.clone(),
        links: links.clone(),
        hearers: HashMap::new(),
        subscribed: HashSet::new(),
        dirty: VecDeque::new(),
        patience: Duration::from_secs_f64(args.recovery.patience),
        terminated: Arc::new(AtomicBool::new(false)),
        hosted,
        open: ids.len(),
        replays: true,
        host_file: hosted.then(|| HostFile::new(host_file.clone(), args.state.sync_state)),
        parked: Vec::new(),
        parked_since: None,
        env_asks: 0,
        quiet: Quiet {
            idle: None,
            timer: args.recovery.timer(args.common.faults.active()),
        },
    };
    let mut resumed = Vec::with_capacity(ids.len());
    for (&id, (state_path, st, from)) in ids.iter().zip(states) {
        let decisions = st.as_ref().map_or(Vec::new(), |s| s.decisions.to_vec());
        let epochs = crate::decisions::epochs_after(&base, &decisions)?;
        let setup = epochs.at(0).clone();
        let mut neighbours = match joining {
            true => args.neighbours.clone(),
            false => epochs.neighbours_ever(id),
        };
        neighbours.sort_unstable();
        neighbours.dedup();
        let faults = args
            .common
            .faults
            .layer(Who::Agent(id), &state_path, st.is_some())?;
        let out = Outbox::new(session.clone(), &run_name, &agent_name(id)).with_faults(faults);
        // A new agent (--join) gets its core once admitted (`AgentCore::join`, below); until
        // then it holds agent 0's, which nothing drives.
        let core = AgentCore::new(setup.clone(), if joining { 0 } else { id });
        let agent = Agent {
            out,
            run: run_name.clone(),
            me: agent_name(id),
            id,
            core,
            epochs,
            base: base.clone(),
            decisions,
            announced: None,
            saved: Vec::new(),
            rewinds: 0,
            ahead: Vec::new(),
            replay: VecDeque::new(),
            links: links.clone(),
            leave_at: args.leave_at,
            move_at: args.move_at.map(|t| (t, args.move_to.clone())),
            asked_to_leave: false,
            released: false,
            pending_join: None,
            live_join: false,
            left_core: None,
            env_alive: true,
            go: None,
            monitors: Vec::new(),
            theta_before: Vec::new(),
            keys: keys.clone(),
            rejected: 0,
            duplicates: 0,
            state_path,
            sync_state: args.state.sync_state,
            finished: false,
            stopped: false,
            asks: [0, 0],
            copy: false,
            encoded: None,
            unsaved: false,
        };
        let now = Instant::now();
        h.slots.push(Slot {
            agent,
            out: Vec::new(),
            answered: false,
            progress: now,
            next_ask: now,
            // A host asks once for all its agents' observations (retransmit.rs).
            timer: match hosted {
                true => args.recovery.timer(args.common.faults.active()),
                false => args
                    .recovery
                    .timer(args.common.faults.active())
                    .observations_backstopped(),
            },
            neighbours,
            closed: false,
            saved_done: None,
            waits: net::retransmit::WaitSampler::new(now, None),
        });
        resumed.push(st.map(|st| (st, from)));
    }
    // Subscriptions first, then the tokens: once the env-server sees a token, the
    // subscriptions are in place (the start-up barrier needs no sleeps).
    h.subscribe_all().await?;
    let nonce = net::process_nonce();
    let mut _tokens = Vec::new();
    if hosted {
        // Before the agents' own: the env-server knows the batch before any agent counts.
        let key = keys.alive_host(&host, &base.hash, &nonce, &ids);
        _tokens.push(net::session::declare_token(&session, &key).await?);
        tracing::info!(
            "agent host `{host}`: runs agents {} ({} of them) in one session",
            format_ids(&ids),
            ids.len()
        );
    }
    if !joining {
        for &id in &ids {
            let key = keys.alive_agent(id, &base.hash, &nonce);
            _tokens.push(net::session::declare_token(&session, &key).await?);
        }
    }
    // A new agent (alone in its process) asks to be admitted first.
    if joining {
        let s = &mut h.slots[0];
        let a = crate::join::ask_to_join(
            &mut s.agent.out,
            &mut h.inbox,
            &keys,
            (run_name.as_str(), s.agent.id, base.hash.as_str()),
            (&s.neighbours, &initial_theta),
            join,
        )
        .await?;
        if std::env::var_os("DSCP_FAULT_EXIT_ON_ADMISSION").is_some() {
            // A test fault (docs/TESTING.md): the process dies once admitted, before its
            // first checkpoint; started again it asks again and is told the same decision.
            tracing::warn!(
                "agent {}: exiting on admission (DSCP_FAULT_EXIT_ON_ADMISSION)",
                s.agent.id
            );
            std::process::exit(9);
        }
        let key = keys.alive_agent(s.agent.id, &base.hash, &nonce);
        _tokens.push(net::session::declare_token(&session, &key).await?);
        let agent = &mut s.agent;
        agent.epochs = crate::decisions::epochs_after(&base, &a.decisions)?;
        agent.decisions = a.decisions.clone();
        agent.core = AgentCore::join(agent.epochs.at(a.first).clone(), agent.id, None)?;
        tracing::info!(
            "agent {}: admitted to run `{run_name}` from iteration {} with edges to {:?}",
            agent.id,
            a.first,
            s.neighbours
        );
        agent.out.gen = agent.decisions.len() as u32;
        agent.pending_join = Some(a.first);
        agent.live_join = true;
        agent.go = Some(a.go);
        agent.replay.extend(a.early.into_iter().map(Delivery::Wire));
        agent.save_state()?;
    }
    let mut fresh = false;
    for (s, st) in h.slots.iter_mut().zip(resumed) {
        let agent = &mut s.agent;
        let id = agent.id;
        match st {
            _ if joining => {}
            Some((st, from)) => {
                tracing::info!(
                    "agent {id}: resuming run `{run_name}` after iteration {} from {}",
                    st.core.completed,
                    from.display()
                );
                // The epoch of the completed iteration, or (an agent waiting to join) of the next.
                let c = st.core.completed;
                let e = match agent.epochs.at(c) {
                    e if e.is_member(id) => e.clone(),
                    _ => agent.epochs.at(c + 1).clone(),
                };
                // Waiting to join (or to come back) at c + 1: the first input of that
                // iteration starts it, as before the restart (begun now, it would run ahead
                // of the members, who may be iterations behind).
                if !agent.epochs.at(c).is_member(id) && e.is_member(id) {
                    tracing::info!("agent {id}: joins at iteration {}", c + 1);
                    agent.pending_join = Some(c + 1);
                    agent.live_join = args.join;
                }
                if hosted {
                    // As it is on disk, until it completes an iteration here.
                    agent.encoded = net::state::to_msgpack(&st).ok();
                }
                let core = st.core.into_owned();
                agent.saved = st
                    .previous
                    .map(Cow::into_owned)
                    .into_iter()
                    .chain([core.clone()])
                    .collect();
                agent.core = AgentCore::restore(e, core)
                    .map_err(|e| format!("checkpoint {}: {e}", from.display()))?;
                agent.out.gen = agent.decisions.len() as u32;
                agent.go = Some(st.go.into_owned());
                agent.monitors = st.monitors.into_owned();
                agent.rejected = st.rejected;
                agent.duplicates = st.duplicates;
                agent.request_resend(None).await?;
            }
            None => {
                fresh = true;
                let setup = agent.epochs.at(0);
                tracing::info!(
                    "agent {id}: joined run `{run_name}` (scenario {} hash {}), waiting for the start",
                    setup.spec.name,
                    setup.hash
                );
                if !agent.epochs.at(1).is_member(id) {
                    let e = agent
                        .epochs
                        .all()
                        .iter()
                        .find(|e| e.is_member(id))
                        .expect("every id of the universe is a member once")
                        .clone();
                    tracing::info!("agent {id}: joins at iteration {}", e.first);
                    agent.pending_join = Some(e.first);
                    agent.core = AgentCore::join(e, id, None)?;
                }
            }
        }
    }
    if fresh && !h.wait_for_go(join).await? {
        let _ = session.close().await;
        return Ok(());
    }
    h.save_host()?;
    for k in 0..h.slots.len() {
        h.start(k).await?;
    }
    // SIGTERM: a request to leave the run (graceful), not a crash; in a host, for every agent.
    {
        let flag = h.terminated.clone();
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .map_err(|e| format!("cannot handle SIGTERM: {e}"))?;
        tokio::spawn(async move {
            term.recv().await;
            flag.store(true, Ordering::SeqCst);
        });
    }
    let result = h.event_loop().await;
    let _ = session.close().await;
    result
}
