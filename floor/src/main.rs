//! `dscp-floor`: the communication floor of a distributed run, measured between the same
//! N + 1 processes with the same session settings and payload sizes, and no algorithm work:
//! - step barrier: the env side sends each agent an observation-sized payload on its own key,
//!   every agent answers with an action-sized payload; time per step;
//! - neighbour rounds: every agent sends a payload to each graph neighbour and starts the
//!   next round once it has all of its neighbours' (as the mix, relay and delta rounds do);
//!   time per round for the mix, relay and delta payload sizes;
//! - neighbour one-way time: agent 0 and its first neighbour ping-pong; half the round trip.
//!
//! `--role env` (holds the router by default) prints one JSON line of results.

use clap::{Parser, ValueEnum};
use common::protocol::wire::{
    Action, Delta, LocalMix, Mix, NeighbourBody, NeighbourMsg, Observation, Relay, Report,
};
use net::session::{Inbox, Publishers};
use net::RunArgs;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    Env,
    Agent,
}

#[derive(Parser)]
#[command(
    name = "dscp-floor",
    about = "Communication floor of a distributed DSCP run"
)]
struct Args {
    #[arg(long, value_enum)]
    role: Role,
    #[arg(long, default_value_t = 0)]
    id: usize,
    #[command(flatten)]
    common: RunArgs,
    /// Lockstep steps to time.
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    /// Neighbour rounds to time per payload size.
    #[arg(long, default_value_t = 300)]
    rounds: usize,
    /// Ping-pongs for the one-way time.
    #[arg(long, default_value_t = 500)]
    pings: usize,
}

#[tokio::main(flavor = "multi_thread", worker_threads = 1)]
async fn main() -> ExitCode {
    match run(Args::parse()).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dscp-floor: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Payloads of the real sizes: JSON of real message types with typical values.
struct Payloads {
    obs: Vec<u8>,
    act: Vec<u8>,
    mix: Vec<u8>,
    relay: Vec<u8>,
    delta: Vec<u8>,
}

fn payloads(run: &str, setup: &common::protocol::scenario::Setup, radius: usize) -> Payloads {
    let (n, d) = (setup.n(), setup.dim());
    let val = |k: usize| -0.123_456_789_012_345_6 * ((k % 97) as f64 + 1.0) / 7.0;
    let vec = |len: usize| -> Arc<[f64]> { (0..len).map(val).collect::<Vec<_>>().into() };
    let msg = |body| NeighbourMsg {
        iteration: 12_345,
        from: 1,
        to: 2,
        body,
    };
    let enc = |m: &NeighbourMsg| net::codec::encode(run, "agent/1", m);
    let reports = (0..radius.max(1) + 1)
        .map(|o| Report {
            origin: o,
            snapshot: Some((3, 1)),
            rewards: vec(19),
            earlier: Arc::from([]),
            features: Arc::from([]),
            values: Arc::from([]),
        })
        .collect();
    Payloads {
        obs: net::codec::encode(
            run,
            "env",
            &Observation {
                iteration: 12_345,
                step: 12,
                state: 7,
                reward: Some(-0.55),
                t1: 9,
                t2: 18,
                done: false,
                features: Default::default(),
            },
        ),
        act: net::codec::encode(
            run,
            "agent/1",
            &Action {
                iteration: 12_345,
                step: 12,
                action: 2,
            },
        ),
        // The mix of the scenario's push-sum: N d values (the paper's), or the entries of
        // agent 0's first edge (localized).
        mix: enc(&msg(
            match common::protocol::estimates::ParamEstimates::new(
                &setup.graph,
                setup.spec.estimates,
                setup.spec.kappa_p,
                0,
                d,
            )
            .outgoing(0)
            {
                NeighbourBody::LocalMix(m) => NeighbourBody::LocalMix(Box::new(LocalMix {
                    p: vec(m.ids.len()),
                    breve: common::protocol::wire::Rows::all(vec(m.ids.len() * d)),
                    ids: m.ids.clone(),
                })),
                _ => NeighbourBody::Mix(Mix {
                    p: 0.987_654_321,
                    breve: vec(n * d),
                }),
            },
        )),
        relay: enc(&msg(NeighbourBody::Relay(Relay { round: 2, reports }))),
        delta: enc(&msg(NeighbourBody::Delta(Delta { delta: vec(d) }))),
    }
}

/// Waits for `count` acks (source 0).
async fn wait_acks(inbox: &mut Inbox, count: usize, timeout: Duration) -> Result<(), String> {
    let mut got = 0;
    while got < count {
        let m = inbox
            .next_before(Instant::now() + timeout)
            .await
            .ok_or("an ack is missing")?;
        got += (m.source == 0) as usize;
    }
    Ok(())
}

// A ping to another than the first agent must not reach the next arm: the `if` stays inside.
#[allow(clippy::collapsible_match)]
async fn run(args: Args) -> Result<(), String> {
    let setup = args.common.setup()?;
    let n = setup.n();
    let keys = args.common.keys()?;
    let base = keys.base().to_string();
    let p = payloads(
        &args.common.net.run,
        &setup,
        setup.graph.neighbours(0).len(),
    );
    let config = match args.role {
        Role::Env => {
            args.common
                .net
                .zenoh_config(net::args::Mode::Router, &["tcp/127.0.0.1:7447"], &[])?
        }
        Role::Agent => {
            args.common
                .net
                .zenoh_config(net::args::Mode::Client, &[], &["tcp/127.0.0.1:7447"])?
        }
    };
    let session = net::session::open(config, Duration::from_secs(30)).await?;
    let mut inbox = Inbox::default();
    let mut pubs = Publishers::default();
    let timeout = Duration::from_secs(30);
    match args.role {
        Role::Env => {
            inbox
                .subscribe(&session, &format!("{base}/floor/ack/*"), 0)
                .await?;
            inbox
                .watch_liveliness(&session, &format!("{base}/floor/alive/*"), 1)
                .await?;
            let mut joined = 0;
            while joined < n {
                let m = inbox
                    .next_before(Instant::now() + timeout)
                    .await
                    .ok_or("agents did not join")?;
                joined += (m.source == 1) as usize;
            }
            // Step barrier.
            let t0 = Instant::now();
            for _ in 0..args.steps {
                for i in 0..n {
                    pubs.put(&session, &format!("{base}/floor/obs/{i}"), p.obs.clone())
                        .await?;
                }
                wait_acks(&mut inbox, n, timeout).await?;
            }
            let step_ms = t0.elapsed().as_secs_f64() * 1e3 / args.steps as f64;
            // Neighbour rounds: agents run them on their own and ack when done.
            let mut round_ms = Vec::new();
            for kind in ["mix", "relay", "delta"] {
                let t0 = Instant::now();
                pubs.put(&session, &format!("{base}/floor/ctl/{kind}"), Vec::new())
                    .await?;
                wait_acks(&mut inbox, n, timeout).await?;
                round_ms.push(t0.elapsed().as_secs_f64() * 1e3 / args.rounds as f64);
            }
            // One-way time between agent 0 and its first neighbour.
            pubs.put(&session, &format!("{base}/floor/ctl/ping"), Vec::new())
                .await?;
            let m = inbox
                .next_before(Instant::now() + timeout)
                .await
                .ok_or("no ping result")?;
            let one_way_ms: f64 = String::from_utf8_lossy(&m.payload)
                .parse()
                .map_err(|_| "bad ping result")?;
            pubs.put(&session, &format!("{base}/floor/ctl/stop"), Vec::new())
                .await?;
            let out = serde_json::json!({
                "n": n,
                "step_ms": step_ms,
                "mix_round_ms": round_ms[0],
                "relay_round_ms": round_ms[1],
                "delta_round_ms": round_ms[2],
                "neighbour_one_way_ms": one_way_ms,
                "payload_bytes": { "obs": p.obs.len(), "act": p.act.len(), "mix": p.mix.len(), "relay": p.relay.len(), "delta": p.delta.len() },
            });
            println!("{out}");
        }
        Role::Agent => {
            let i = args.id;
            let nbrs = setup.graph.neighbours(i).to_vec();
            inbox
                .subscribe(&session, &format!("{base}/floor/obs/{i}"), 0)
                .await?;
            inbox
                .subscribe(&session, &format!("{base}/floor/edge/*/{i}"), 1)
                .await?;
            inbox
                .subscribe(&session, &format!("{base}/floor/ctl/*"), 2)
                .await?;
            inbox
                .subscribe(&session, &format!("{base}/floor/ping/{i}"), 3)
                .await?;
            let _token = session
                .liveliness()
                .declare_token(format!("{base}/floor/alive/{i}"))
                .await
                .map_err(|e| e.to_string())?;
            let ack = format!("{base}/floor/ack/{i}");
            loop {
                let m = inbox
                    .next_before(Instant::now() + timeout)
                    .await
                    .ok_or("the env side went quiet")?;
                match m.source {
                    0 => pubs.put(&session, &ack, p.act.clone()).await?,
                    2 if m.key.ends_with("/stop") => break,
                    2 if m.key.ends_with("/ping") => {
                        if i == 0 {
                            let other = nbrs[0];
                            let t0 = Instant::now();
                            for _ in 0..args.pings {
                                pubs.put(
                                    &session,
                                    &format!("{base}/floor/ping/{other}"),
                                    p.delta.clone(),
                                )
                                .await?;
                                loop {
                                    let r = inbox
                                        .next_before(Instant::now() + timeout)
                                        .await
                                        .ok_or("no pong")?;
                                    if r.source == 3 {
                                        break;
                                    }
                                }
                            }
                            let one_way =
                                t0.elapsed().as_secs_f64() * 1e3 / args.pings as f64 / 2.0;
                            pubs.put(&session, &ack, one_way.to_string().into_bytes())
                                .await?;
                        }
                    }
                    2 => {
                        let payload = match m.key.rsplit('/').next() {
                            Some("mix") => &p.mix,
                            Some("relay") => &p.relay,
                            _ => &p.delta,
                        };
                        for _ in 0..args.rounds {
                            for &l in &nbrs {
                                pubs.put(
                                    &session,
                                    &format!("{base}/floor/edge/{i}/{l}"),
                                    payload.clone(),
                                )
                                .await?;
                            }
                            let mut got = 0;
                            while got < nbrs.len() {
                                let r = inbox
                                    .next_before(Instant::now() + timeout)
                                    .await
                                    .ok_or("a neighbour went quiet")?;
                                got += (r.source == 1) as usize;
                            }
                        }
                        pubs.put(&session, &ack, Vec::new()).await?;
                    }
                    3 => {
                        // Pong back to agent 0.
                        pubs.put(&session, &format!("{base}/floor/ping/0"), p.delta.clone())
                            .await?;
                    }
                    _ => {}
                }
            }
        }
    }
    let _ = session.close().await;
    Ok(())
}
