//! The start of a session: the checkpoint read back and checked, the subscriptions, the
//! served model's check, the join barrier, the start signal, and the first episode (or, after
//! a restart, the request for what the agents hold of the one in flight).

use super::{expected_of, resend_since, start_episode, Session};
use crate::*;

impl Session {
    pub(super) async fn open(args: Args, custom: EnvFactory) -> Result<Session, String> {
        let base = Arc::new(args.common.setup_with(custom)?);
        args.common.faults.check()?;
        args.recovery.check()?;
        let decider = match args.evict_after {
            Some(s) => Some(decide::Decider::new(s, args.recovery.patience, &base)?),
            None => None,
        };
        let n = base.n();
        let total = base.spec.iterations;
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
            if st.scenario_hash != base.hash {
                return Err(format!("checkpoint {p}: field `scenario_hash` is {}, the scenario given has hash {}: restart with the same scenario and overrides, or --fresh", st.scenario_hash, base.hash));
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
        let epochs = decide::epochs_after(&base, &decisions, &out_dir)?;
        let setup = epochs.at(0).clone();
        let config = args.common.net.zenoh_config_patient(
            net::args::Mode::Router,
            &["tcp/127.0.0.1:7447"],
            &[],
            args.recovery.patience,
        )?;
        let join = Duration::from_secs_f64(args.join_timeout);
        let patience = Duration::from_secs_f64(args.recovery.patience);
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
        let token =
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
            moving: BTreeMap::new(),
            refused: BTreeMap::new(),
            universe: epochs.universe(),
        };
        server.out.gen = server.gen();
        // Evicted: removed without asking (a comeback is refused; no final status comes). An
        // agent that left on request sent its status (in the checkpoint) and may join again.
        server.evicted = server
            .decisions
            .iter()
            .filter(|d| !d.requested)
            .flat_map(|d| d.leave.iter().copied())
            .collect();
        let awaited = server.awaited().len();
        match &resumed {
            Some(st) => println!("env-server: resuming run `{}` after iteration {} from {}; waiting for {awaited} agents", server.run, st.env.completed, state_path.display()),
            None => println!("env-server: run `{}`, scenario {} (hash {}), N = {n}, {total} iterations; waiting for {n} agents", server.run, setup.spec.name, setup.hash),
        }
        if let Some(m) = model.as_mut() {
            // The model is checked first; if it is missing or wrong the agents are told (abort).
            let hello = net::model::hello_of(&setup, &server.run);
            let key = server.keys.model("info");
            println!("env-server: asking for the served model on {key}");
            let info = match m.hello(&hello, join).await {
                Ok(info) => info,
                Err(e) => return server.abort(e).await,
            };
            let served = setup
                .env
                .served()
                .expect("a model is asked only when served");
            if let Err(e) = check_info(served, n, &info) {
                return server.abort(format!("{key}: {e}")).await;
            }
        }
        server
            .join_barrier(
                &mut inbox,
                join,
                args.expect_watchers,
                decider
                    .as_ref()
                    .filter(|_| resumed.is_some())
                    .map(|d| d.after),
            )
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
        let back = server
            .awaited()
            .iter()
            .filter(|i| server.members.contains_key(i))
            .count();
        match back {
            back if back < awaited => {
                println!("env-server: {back} of {awaited} agents back; starting")
            }
            _ => println!("env-server: all {awaited} agents joined; starting"),
        }

        let restarted = resumed.is_some();
        let mut previous: Option<EnvCheckpoint> = None;
        let (env, steps, elapsed_before, monitor_state, statuses) = match resumed {
            Some(st) => {
                let env = EnvCore::restore(epochs.at(st.env.completed).clone(), &st.env).map_err(
                    |e| format!("checkpoint {}: field `env`: {e}", state_path.display()),
                )?;
                previous = st.previous;
                (env, st.steps, st.elapsed_s, Some(st.monitor), st.statuses)
            }
            None => (EnvCore::new(setup.clone()), 0, 0.0, None, BTreeMap::new()),
        };
        let last_checkpoint = env.checkpoint();
        let monitor = monitor::Monitor::new(
            epochs,
            &out_dir,
            args.monitor_every,
            &args,
            total,
            monitor_state,
        )?;
        let now = Instant::now();
        let mut s = Session {
            base,
            setup,
            decider,
            out_dir,
            state_path,
            monitor_every: args.monitor_every,
            sync_state: args.state.sync_state,
            total,
            n,
            patience,
            go,
            _token: token,
            expected: expected_of(epochs, total, &server),
            statuses_given_up: Vec::new(),
            server,
            inbox,
            model,
            epochs,
            env,
            last_checkpoint,
            previous,
            monitor,
            steps,
            statuses,
            out: Vec::new(),
            answered: false,
            summary: None,
            started: now,
            elapsed_before,
            timer: args.recovery.timer(args.common.faults.active()),
            waits: net::retransmit::WaitSampler::new(now, None),
            progress: now,
            next_ask: now,
            next_line: 0,
            last_line_at: now,
        };
        if restarted {
            // A restart: the agents may hold actions, telemetry and statuses this process lost.
            let since = resend_since(&s.env, &s.monitor);
            s.server.request_resend(since, None).await?;
            // A leaver whose final status has not come and whose process is not here (it
            // died before this restart, so this process never saw it go) counts as gone from
            // now: `--evict-after` gives its status up as if it had seen it go.
            let last = s.epochs.at(total);
            for i in s.statuses_missing() {
                if !last.is_member(i) && !s.server.members.contains_key(&i) {
                    s.server.left_at.entry(i).or_insert(now);
                }
            }
        } else {
            s.save(0.0)?;
        }
        if s.env.completed() < total {
            let next = s.env.completed() + 1;
            start_episode(&mut s.env, s.epochs, next, &mut s.out)?;
            s.steps += s.env.horizons().map_or(0, |h| h.steps());
        }
        s.progress = Instant::now();
        s.waits = net::retransmit::WaitSampler::new(
            s.progress,
            s.env.wanted().map(|w| (w.iteration, w.what)),
        );
        s.timer.waiting_for(s.env.wanted().as_ref());
        s.next_ask = s.progress + s.timer.timeout();
        let step = (total / 10).max(1);
        s.next_line = (s.env.completed() / step + 1) * step;
        s.last_line_at = Instant::now();
        Ok(s)
    }
}
