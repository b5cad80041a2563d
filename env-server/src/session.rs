//! The session loop: the model check, the join barrier, the episodes in lockstep, telemetry, the end of the run.

use crate::*;

pub(crate) async fn run(args: Args, custom: EnvFactory) -> Result<(), String> {
    let base = Arc::new(args.common.setup_with(custom)?);
    args.common.faults.check()?;
    args.recovery.check()?;
    let decider = match args.evict_after {
        Some(s) => Some(decide::Decider::new(s, args.recovery.patience, &base)?),
        None => None,
    };
    let setup = base.clone();
    let n = setup.n();
    let total = setup.spec.iterations;
    let keys = args.common.keys()?;
    let out_dir = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("results").join(&args.common.net.run));
    std::fs::create_dir_all(&out_dir)
        .map_err(|e| format!("cannot create {}: {e}", out_dir.display()))?;
    let (state_path, resumed): (PathBuf, Option<EnvState>) = args
        .state
        .load(out_dir.join("state").join("env-server.json"))?;
    if let Some(st) = &resumed {
        let p = state_path.display();
        if st.run != args.common.net.run {
            return Err(format!(
                "checkpoint {p}: field `run` is `{}`, this run is `{}` (use --fresh to start over)",
                st.run, args.common.net.run
            ));
        }
        if st.scenario_hash != setup.hash {
            return Err(format!("checkpoint {p}: field `scenario_hash` is {}, the scenario given has hash {}: restart with the same scenario and overrides, or --fresh", st.scenario_hash, setup.hash));
        }
        if st.monitor_every != args.monitor_every {
            return Err(format!(
                "checkpoint {p}: field `monitor_every` is {}, but --monitor-every {} was given",
                st.monitor_every, args.monitor_every
            ));
        }
        let evictions = st.decisions.iter().filter(|d| !d.requested).count();
        if evictions > 0 && decider.is_none() {
            return Err(format!("checkpoint {p}: field `decisions` holds {evictions} evictions, but --evict-after was not given"));
        }
    }
    // Membership changes scripted in the scenario, and those decided so far: every process
    // switches at the same boundaries, so each builds the epochs itself.
    let decisions = resumed.as_ref().map_or(Vec::new(), |s| s.decisions.clone());
    let mut epochs = decide::epochs_after(&base, &decisions, &out_dir)?;
    let setup = epochs.at(0).clone();
    let config = args.common.net.zenoh_config_patient(
        net::args::Mode::Router,
        &["tcp/127.0.0.1:7447"],
        &[],
        args.recovery.patience,
    )?;
    let join = Duration::from_secs_f64(args.join_timeout);
    let patience = Duration::from_secs_f64(args.recovery.patience);
    let mut timer = args.recovery.timer();
    let session = net::session::open(config, Duration::from_secs(10)).await?;
    let mut inbox = Inbox::default();
    inbox.subscribe(&session, &keys.act_all(), ACT).await?;
    inbox
        .subscribe(&session, &keys.act_hosts_all(), ACT_HOST)
        .await?;
    inbox
        .subscribe(&session, &keys.status_all(), STATUS)
        .await?;
    if args.monitor_every > 0 {
        inbox
            .subscribe(&session, &keys.monitor_all(), MONITOR)
            .await?;
    }
    inbox
        .subscribe(&session, &keys.resend_all(), RESEND)
        .await?;
    inbox
        .subscribe(&session, &keys.resend_hosts_all(), RESEND_HOST)
        .await?;
    inbox
        .watch_liveliness(&session, &keys.alive_all(), ALIVE)
        .await?;
    let nonce = net::process_nonce();
    let _token =
        net::session::declare_token(&session, &keys.alive_env(&setup.hash, &nonce)).await?;
    if !(args.model_timeout.is_finite() && args.model_timeout > 0.0) {
        return Err(format!(
            "--model-timeout must be a positive number of seconds, got {}",
            args.model_timeout
        ));
    }
    let mut model = match setup.env.served() {
        Some(_) => {
            let timeout = Duration::from_secs_f64(args.model_timeout);
            Some(net::model::ModelClient::new(&session, &keys, timeout).await?)
        }
        None => None,
    };
    let faults = args
        .common
        .faults
        .layer(Who::Env, &state_path, resumed.is_some())?;
    let mut server = Server {
        out: Outbox::new(session, &args.common.net.run, "env").with_faults(faults),
        keys,
        run: args.common.net.run.clone(),
        setup: setup.clone(),
        members: BTreeMap::new(),
        hosts: BTreeMap::new(),
        host_of: std::collections::HashMap::new(),
        nonce,
        rejected: resumed.as_ref().map_or(0, |s| s.rejected),
        duplicates: resumed.as_ref().map_or(0, |s| s.duplicates),
        rejoins: 0,
        asks: [0, 0],
        copy: false,
        sent_gen: 0,
        decisions,
        left_at: BTreeMap::new(),
        evicted: BTreeSet::new(),
        leaving: BTreeSet::new(),
        released: Vec::new(),
        joining: BTreeMap::new(),
        refused: BTreeMap::new(),
        universe: epochs.universe(),
    };
    server.out.gen = server.gen();
    server.evicted = server
        .decisions
        .iter()
        .flat_map(|d| d.leave.iter().copied())
        .collect();
    match &resumed {
        Some(st) => println!("env-server: resuming run `{}` after iteration {} from {}; waiting for {n} agents", server.run, st.env.completed, state_path.display()),
        None => println!("env-server: run `{}`, scenario {} (hash {}), N = {n}, {total} iterations; waiting for {n} agents", server.run, setup.spec.name, setup.hash),
    }
    if let Some(m) = model.as_mut() {
        // The model is checked first; if it is missing or wrong the agents are told (abort).
        let hello = ModelHello {
            run: server.run.clone(),
            scenario: setup.spec.name.clone(),
            n_agents: n,
            edges: setup.graph.edges(),
            kappa_r: setup.spec.kappa_r,
            params: match &setup.spec.environment {
                EnvSpec::Served(m) => m.params.clone(),
                _ => serde_json::Value::Null,
            },
        };
        let key = server.keys.model("info");
        println!("env-server: asking for the served model on {key}");
        let info = match m.hello(&hello, join).await {
            Ok(info) => info,
            Err(e) => return server.abort(e).await,
        };
        let want = (n, setup.env.n_states(), setup.env.n_actions());
        if (info.n_agents, info.n_states, info.n_actions) != want {
            let e = format!(
                "the model on {key} has {} agents, {} states and {} actions; the scenario {}, {} and {}",
                info.n_agents, info.n_states, info.n_actions, want.0, want.1, want.2
            );
            return server.abort(e).await;
        }
    }
    server
        .join_barrier(&mut inbox, join, args.expect_watchers)
        .await?;
    let go = Control {
        kind: ControlKind::Go,
        scenario_hash: setup.hash.clone(),
        start: 1,
        iterations: total,
        monitor_every: args.monitor_every,
        reason: None,
        decisions_possible: decider.is_some(),
        decisions: Vec::new(),
        released: Vec::new(),
        refused: Default::default(),
    };
    server.control(&go).await?;
    // A restart after decisions: agents that missed one learn it now.
    server.announce().await?;
    println!("env-server: all {n} agents joined; starting");

    let restarted = resumed.is_some();
    // The env core at the last two boundaries (the one before is kept only while decisions
    // are possible: a decision may redo the iteration last completed).
    let mut previous: Option<EnvCheckpoint> = None;
    let (mut env, mut steps, elapsed_before, monitor_state) = match resumed {
        Some(st) => {
            let env = EnvCore::restore(epochs.at(st.env.completed).clone(), &st.env)
                .map_err(|e| format!("checkpoint {}: field `env`: {e}", state_path.display()))?;
            previous = st.previous;
            (env, st.steps, st.elapsed_s, Some(st.monitor))
        }
        None => (EnvCore::new(setup.clone()), 0, 0.0, None),
    };
    let mut last_checkpoint = env.checkpoint();
    let mut monitor = monitor::Monitor::new(
        epochs,
        &out_dir,
        args.monitor_every,
        &args,
        total,
        monitor_state,
    )?;
    let started = Instant::now();
    let wall = |started: Instant| elapsed_before + started.elapsed().as_secs_f64();
    let save = |env: &EnvCheckpoint,
                previous: &Option<EnvCheckpoint>,
                monitor: &monitor::Monitor,
                steps: u64,
                server: &Server,
                wall: f64| {
        let st = EnvState {
            run: server.run.clone(),
            scenario_hash: setup.hash.clone(),
            monitor_every: args.monitor_every,
            env: env.clone(),
            monitor: monitor.state(),
            steps,
            rejected: server.rejected,
            duplicates: server.duplicates,
            elapsed_s: wall,
            decisions: server.decisions.clone(),
            previous: previous.clone(),
        };
        net::state::save(&state_path, &st, args.state.sync_state)
    };
    if restarted {
        // A restart: the agents may hold actions, telemetry and statuses this process lost.
        server
            .request_resend(resend_since(&env, &monitor), None)
            .await?;
    } else {
        save(&last_checkpoint, &previous, &monitor, steps, &server, 0.0)?;
    }
    let mut out = Vec::new();
    if env.completed() < total {
        let next = env.completed() + 1;
        start_episode(&mut env, epochs, next, &mut out)?;
        steps += env.horizons().map_or(0, |h| h.steps());
    }
    let mut statuses: BTreeMap<usize, Status> = BTreeMap::new();
    // The agents whose final status ends the run: every id that is a member in some
    // iteration of 1..=total (under a schedule, one that joins later has none to send).
    let expected_of = |epochs: &EpochSetups, server: &Server| -> Vec<usize> {
        (0..epochs.universe())
            .filter(|&i| epochs.last_iteration(i, total).is_some() && !server.evicted.contains(&i))
            .collect()
    };
    let mut expected = expected_of(epochs, &server);
    let mut progress = Instant::now();
    // The wait in progress (iteration, what) and when it began (agent hosts, below).
    let mut waits =
        net::retransmit::WaitSampler::new(progress, env.wanted().map(|w| (w.iteration, w.what)));
    timer.waiting_for(env.wanted().as_ref());
    let mut next_ask = progress + timer.timeout();
    // The outputs in `out` answer a resend request.
    let mut answered = false;
    let mut next_line = (env.completed() / (total / 10).max(1) + 1) * (total / 10).max(1);
    let mut last_line_at = Instant::now();
    let mut summary: Option<String> = None;
    loop {
        // A finished episode is durable before its last observations leave.
        if let Some(t) = out.iter().find_map(|o| match o {
            EnvOutput::Done(t) => Some(*t),
            _ => None,
        }) {
            if let Some(g) = env.last_return() {
                monitor.add_return(t, g);
            }
            monitor.episode_done(t, wall(started))?;
            let now = env.checkpoint();
            if decider.is_some() {
                previous = Some(std::mem::replace(&mut last_checkpoint, now));
            } else {
                last_checkpoint = now;
            }
            save(
                &last_checkpoint,
                &previous,
                &monitor,
                steps,
                &server,
                wall(started),
            )?;
        }
        // The observations for the agents of a host go in one message per host, sent before
        // anything else of the burst that follows them (the order of sends is kept).
        let mut batches: BTreeMap<String, Vec<(usize, Observation)>> = BTreeMap::new();
        for o in std::mem::take(&mut out) {
            if !matches!(o, EnvOutput::Observe { .. }) {
                server.send_batches(&mut batches, answered).await?;
            }
            match o {
                EnvOutput::Observe { to, obs } => match server.host_of.get(&to) {
                    Some(h) => batches.entry(h.clone()).or_default().push((to, obs)),
                    None => {
                        let key = server.keys.obs(to);
                        server.out.send_copy(&key, &obs, answered).await?
                    }
                },
                EnvOutput::Done(t) => {
                    // Every tenth of the run, and at most every 2 s in between (the launcher's
                    // progress bar reads these lines).
                    if t >= next_line
                        || t == total
                        || last_line_at.elapsed() >= Duration::from_secs(2)
                    {
                        last_line_at = Instant::now();
                        let w = wall(started);
                        println!(
                            "env-server: iteration {t}/{total} ({:.0} it/s{}){}",
                            t as f64 / w,
                            if epochs.is_fixed() {
                                String::new()
                            } else {
                                format!(", {} members", epochs.at(t).n_members())
                            },
                            monitor.last_line()
                        );
                        if t >= next_line {
                            next_line = t + (total / 10).max(1);
                        }
                    }
                    // Agents that left on request at this boundary are needed by nobody now
                    // (every member acted in all of episode t, so has completed t - 1).
                    let done: Vec<usize> = server
                        .decisions
                        .iter()
                        .filter(|d| d.at == t && d.requested)
                        .flat_map(|d| d.leave.iter().copied())
                        .filter(|i| !server.released.contains(i))
                        .collect();
                    if !done.is_empty() {
                        server.released.extend(done);
                        server.announce().await?;
                    }
                    // Members that asked to leave and new agents that asked to join: out
                    // of (or in) the run from iteration t + 1 on, decided before its episode
                    // starts (nothing is redone; the leavers complete t).
                    let asked: Vec<usize> = std::mem::take(&mut server.leaving)
                        .into_iter()
                        .filter(|&i| t < total && epochs.at(t + 1).is_member(i))
                        .collect();
                    let joins = match t < total {
                        true => decide::admissible(&mut server, (t + 1, epochs.at(t + 1)), &asked),
                        false => Vec::new(),
                    };
                    let decided = match (asked.is_empty() && joins.is_empty(), t < total) {
                        (false, true) => {
                            let d = decide::requested(t, asked.clone(), joins.clone());
                            match decide::decide(&mut server, &base, &out_dir, d) {
                                Ok(e) => Some(e),
                                // A join that cannot be made is refused; the run goes on.
                                Err(e) if asked.is_empty() => {
                                    let why = format!("cannot join at iteration {}: {e}", t + 1);
                                    decide::refuse(&mut server, &joins, &why);
                                    server.announce().await?;
                                    None
                                }
                                Err(e) => {
                                    return server
                                        .abort(format!("cannot let agents {asked:?} leave: {e}"))
                                        .await
                                }
                            }
                        }
                        _ => None,
                    };
                    if let Some(next) = decided {
                        epochs = next;
                        let cause = server
                            .decisions
                            .last()
                            .map_or(String::new(), |d| d.cause.clone());
                        monitor.rollback(epochs, t + 1, &[])?;
                        statuses.retain(|_, s| s.iteration <= t);
                        expected = expected_of(epochs, &server);
                        save(
                            &last_checkpoint,
                            &previous,
                            &monitor,
                            steps,
                            &server,
                            wall(started),
                        )?;
                        server.announce().await?;
                        println!(
                            "env-server: decision {}: {cause}; {} members from iteration {}",
                            server.gen(),
                            epochs.at(t + 1).n_members(),
                            t + 1
                        );
                    }
                    if t < total {
                        start_episode(&mut env, epochs, t + 1, &mut out)?;
                        steps += env.horizons().map_or(0, |h| h.steps());
                    }
                }
                EnvOutput::Dropped { kind, reason } => server.note_drop(kind, &reason),
                EnvOutput::Ask(q) => {
                    let m = model.as_mut().expect("only a served environment asks");
                    let answer = match m.ask(&q).await {
                        Ok(r) => env.handle(EnvInput::Answer(r), &mut out),
                        Err(e) => Err(e),
                    };
                    if let Err(e) = answer {
                        return server.abort(e).await;
                    }
                }
            }
        }
        server.send_batches(&mut batches, answered).await?;
        answered = false;
        if !out.is_empty() {
            continue;
        }
        if summary.is_none()
            && statuses.len() == expected.len()
            && env.completed() == total
            && monitor.complete()
        {
            let agent_rejected: u64 = statuses.values().map(|s| s.dropped).sum();
            let agent_duplicates: u64 = statuses.values().map(|s| s.duplicates).sum();
            let line = monitor.finish(
                &statuses,
                wall(started),
                server.rejected + agent_rejected,
                server.duplicates + agent_duplicates,
                steps,
            )?;
            server.stop(&go).await?;
            summary = Some(line);
            progress = Instant::now();
        }
        if summary.is_some() && server.members.is_empty() {
            break;
        }
        // Membership decisions (--evict-after): members of the epoch in flight whose process
        // has been gone long enough are removed, and the run is redone from a boundary.
        if let (Some(d), None) = (&decider, &summary) {
            let flight = epochs.at((env.completed() + 1).min(total));
            let due = d.due(&server, flight);
            if !due.is_empty() {
                let b = decide::boundary(&env, &server.decisions, &due);
                let cause = format!(
                    "evicted {due:?}: process gone for {:.1} s or more during iteration {}",
                    d.after.as_secs_f64(),
                    (env.completed() + 1).min(total)
                );
                let decision = Decision {
                    gen: 0,
                    at: b,
                    leave: due.clone(),
                    join: Vec::new(),
                    cause: cause.clone(),
                    requested: false,
                };
                let next = match decide::decide(&mut server, &base, &out_dir, decision) {
                    Ok(e) => e,
                    Err(e) => {
                        return server
                            .abort(format!("cannot remove agents {due:?}: {e}"))
                            .await
                    }
                };
                // The env core at the boundary before b: the last checkpoint, or the one
                // before it.
                let target = b - 1;
                if last_checkpoint.completed != target {
                    match previous.take().filter(|p| p.completed == target) {
                        Some(p) => last_checkpoint = p,
                        None => {
                            return server
                                .abort(format!("cannot redo iteration {b}: the env-server holds no checkpoint of iteration {target}"))
                                .await
                        }
                    }
                }
                env = EnvCore::restore(next.at(target).clone(), &last_checkpoint)?;
                epochs = next;
                for i in &due {
                    server.evicted.insert(*i);
                    server.left_at.remove(i);
                }
                monitor.rollback(epochs, b, &due)?;
                statuses.retain(|_, s| s.iteration < b);
                expected = expected_of(epochs, &server);
                save(
                    &last_checkpoint,
                    &previous,
                    &monitor,
                    steps,
                    &server,
                    wall(started),
                )?;
                server.announce().await?;
                println!(
                    "env-server: decision {}: {cause}; iteration {b} is redone by the {} members left",
                    server.gen(),
                    epochs.at(b).n_members()
                );
                start_episode(&mut env, epochs, b, &mut out)?;
                steps += env.horizons().map_or(0, |h| h.steps());
                progress = Instant::now();
                timer.waiting_for(env.wanted().as_ref());
                next_ask = progress + timer.timeout();
                continue;
            }
        }
        // A message the fault layer held back goes out once this burst is over (it arrives
        // after the ones sent behind it).
        server.out.release_held().await?;
        let evict_at = decider
            .as_ref()
            .filter(|_| summary.is_none())
            .and_then(|d| d.next_due(&server, epochs.at((env.completed() + 1).min(total))));
        let deadline = next_ask.min(progress + patience);
        let deadline = evict_at.map_or(deadline, |e| deadline.min(e));
        let Some(m) = inbox.next_before(deadline).await else {
            if evict_at.is_some_and(|e| Instant::now() >= e) {
                continue;
            }
            if Instant::now() >= progress + patience {
                if summary.is_some() {
                    tracing::warn!(
                        "env-server: agents {:?} did not leave within {patience:?} after the stop",
                        server.members.keys().collect::<Vec<_>>()
                    );
                    break;
                }
                let waiting = if env.completed() < total {
                    env.waiting_for()
                } else if statuses.len() < expected.len() {
                    format!(
                        "the final status of agents {:?}",
                        expected
                            .iter()
                            .copied()
                            .filter(|i| !statuses.contains_key(i))
                            .collect::<Vec<_>>()
                    )
                } else {
                    monitor.waiting_for()
                };
                let gone: Vec<usize> = (0..n).filter(|i| !server.members.contains_key(i)).collect();
                let gone = if gone.is_empty() {
                    String::new()
                } else {
                    format!(" (agents {gone:?} left and did not come back)")
                };
                return server
                    .abort(format!(
                        "waited {patience:?} without progress for {waiting}{gone}"
                    ))
                    .await;
            }
            if summary.is_some() {
                server.stop(&go).await?;
            } else {
                // The actions missing, unless telemetry is missing too or the wait has
                // reached --resend-after: then everything held since.
                let since = resend_since(&env, &monitor);
                let want = env
                    .wanted()
                    .filter(|_| !timer.at_bound() && since == env.completed() + 1);
                server.request_resend(since, want).await?;
                // An agent that missed a decision waits for the wrong messages.
                server.announce().await?;
            }
            timer.backed_off();
            next_ask = Instant::now() + timer.timeout();
            continue;
        };
        let mut progressed = false;
        match m.source {
            ACT => {
                if let Some((from, action)) = server
                    .decode_from_agent::<Action>(&m, "act")
                    .filter(|(from, a)| server.current(*from, "action", a.iteration))
                {
                    env.handle(EnvInput::Action { from, action }, &mut out)?;
                    for o in out.iter_mut() {
                        if let EnvOutput::Dropped { reason, .. } = o {
                            *reason = format!("key {}: {reason}", m.key);
                        }
                    }
                    progressed = !out.iter().any(|o| matches!(o, EnvOutput::Dropped { .. }));
                }
            }
            ACT_HOST => {
                for (from, action) in server.decode_batch(&m) {
                    let before = out.len();
                    env.handle(EnvInput::Action { from, action }, &mut out)?;
                    for o in out[before..].iter_mut() {
                        if let EnvOutput::Dropped { reason, .. } = o {
                            *reason = format!("key {} (agent {from}): {reason}", m.key);
                        }
                    }
                    progressed |= !out[before..]
                        .iter()
                        .any(|o| matches!(o, EnvOutput::Dropped { .. }));
                }
            }
            STATUS => {
                if let Some((from, s)) = server
                    .decode_from_agent::<Status>(&m, "status")
                    .filter(|(from, s)| server.current(*from, "status", s.iteration))
                {
                    if let Some(neighbours) = s.join {
                        let flight = (env.completed() + 1).min(total);
                        let done = summary.is_some() || env.completed() >= total;
                        decide::ask_to_join(
                            &mut server,
                            epochs,
                            flight,
                            from,
                            (neighbours, s.theta),
                            done,
                        );
                        // It needs the start signal, and the decisions if one admitted it.
                        server.control(&go).await?;
                        server.announce().await?;
                        continue;
                    }
                    if s.leaving {
                        if epochs.at((env.completed() + 1).min(total)).is_member(from)
                            && server.leaving.insert(from)
                        {
                            println!(
                                "env-server: agent {from} asks to leave after iteration {}",
                                s.iteration
                            );
                        }
                        continue;
                    }
                    // An agent that leaves for good sends its status after its last iteration.
                    let Some(last) = epochs.last_iteration(from, total) else {
                        server.note_drop(DropKind::Invalid, &format!("key {}: a status of agent {from}, which is a member in none of iterations 1..={total}", m.key));
                        continue;
                    };
                    if s.iteration != last
                        || s.theta.len() != setup.dim()
                        || !s.theta.iter().all(|x| x.is_finite())
                    {
                        server.note_drop(DropKind::Invalid, &format!("key {}: status of agent {from} for iteration {} with {} values (expected iteration {last}, {} finite values)", m.key, s.iteration, s.theta.len(), setup.dim()));
                    } else if let std::collections::btree_map::Entry::Vacant(e) =
                        statuses.entry(from)
                    {
                        e.insert(s);
                        progressed = true;
                    } else {
                        server.note_drop(
                            DropKind::Duplicate,
                            &format!("status of agent {from} again"),
                        );
                    }
                }
            }
            MONITOR => {
                if let Some((from, r)) = server
                    .decode_from_agent::<Monitor>(&m, "monitor")
                    .filter(|(from, r)| server.current(*from, "monitor report", r.iteration))
                {
                    match monitor.add(from, r, wall(started)) {
                        Ok(true) => progressed = true,
                        Ok(false) => server.note_drop(
                            DropKind::Duplicate,
                            &format!("monitor report of agent {from} again"),
                        ),
                        Err(e) => {
                            server.note_drop(DropKind::Invalid, &format!("key {}: {e}", m.key))
                        }
                    }
                }
            }
            RESEND if m.key.ends_with("/resend/env") => {} // our own request
            RESEND | RESEND_HOST => {
                // An agent asks again for what it missed; an agent host once for all its agents.
                let asked = match m.source {
                    RESEND => server
                        .decode_from_agent::<Resend>(&m, "resend")
                        .map(|(from, ask)| (format!("agent {from}"), vec![from], ask)),
                    _ => server
                        .decode_host_resend(&m)
                        .map(|(h, ids, ask)| (format!("agent host `{h}`"), ids, ask)),
                };
                if let Some((who, ids, ask)) = asked {
                    if summary.is_some() {
                        server.stop(&go).await?;
                    } else {
                        tracing::debug!("env-server: {who} asks again for {ask}");
                        server.announce().await?;
                        for to in ids {
                            let input = match &ask.want {
                                Some(want) => EnvInput::Want {
                                    to,
                                    want: want.clone(),
                                },
                                None => EnvInput::Resend {
                                    to,
                                    since: ask.since,
                                },
                            };
                            env.handle(input, &mut out)?;
                        }
                        answered = true;
                    }
                }
            }
            ALIVE => {
                server
                    .membership(&m, env.completed() + 1, summary.is_some())
                    .await?
            }
            _ => {}
        }
        if progressed {
            let now = Instant::now();
            let wait = env.wanted().map(|w| (w.iteration, w.what));
            // (With agent hosts the actions of a step come in a few batches: sampled per wait.)
            let bursts = !server.hosts.is_empty();
            waits.progress(&mut timer, bursts, now, progress, wait, server.copy);
            timer.waiting_for(env.wanted().as_ref());
            progress = now;
            next_ask = progress + timer.timeout();
        }
    }
    // Only now: a restart before the agents have left must find the finished run, not start
    // a new one over its results.
    net::state::remove(&state_path)?;
    println!("{}", summary.expect("the loop ends after the summary"));
    println!("env-server: {}", net::session::published_line());
    if let Some(f) = server.out.fault_summary() {
        println!(
            "env-server: {f}; resend requests: {} targeted, {} for everything; resend timer: {}",
            server.asks[0],
            server.asks[1],
            timer.describe()
        );
    } else if server.asks != [0, 0] {
        println!(
            "env-server: resend requests: {} targeted, {} for everything; resend timer: {}",
            server.asks[0],
            server.asks[1],
            timer.describe()
        );
    }
    if let Some(m) = &model {
        println!(
            "env-server: served model: {} questions answered, {:.0} us each on average",
            m.answered,
            m.waited.as_secs_f64() * 1e6 / m.answered.max(1) as f64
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
