//! Bad input sent from a real Zenoh session into a running deployment: malformed JSON, an
//! unknown schema version, wrong vector lengths, non-finite and non-positive values,
//! out-of-range actions and states, a message from a non-neighbour, a sender that does not
//! match its key, a key of no agent. Each must be rejected, counted and logged with its key
//! and reason; every process keeps running and the result is bit-identical to the clean run.

use common::protocol::wire::{Action, Mix, NeighbourBody, NeighbourMsg, Observation};
use dscp_tests::deploy::{
    agent, client_config, client_runtime, common_args, env_server, expect_success,
    final_theta_bits, free_port, in_process_bits, serial, temp_dir,
};
use dscp_tests::{scenario_path, spec};
use net::codec::encode;
use std::sync::Arc;
use std::time::Duration;

/// (key suffix, payload, the process whose log must name it, a phrase of the reason)
type Case = (String, Vec<u8>, &'static str, &'static str);

fn cases(t: u64, stranger: usize, n_states: usize) -> Vec<Case> {
    let run = "bad-input";
    let mix = |from: usize, p: f64, len: usize| NeighbourMsg {
        iteration: t,
        from,
        to: 1,
        body: NeighbourBody::Mix(Mix {
            p,
            breve: Arc::from(vec![0.0; len]),
        }),
    };
    let nd = 10 * spec("paper-path-planning").build().unwrap().dim();
    let obs = |state: usize| Observation {
        iteration: t,
        step: 500,
        state,
        reward: Some(0.0),
        t1: 1,
        t2: 1,
        done: false,
        features: Default::default(),
    };
    vec![
        ("edge/0/1/mix".into(), b"{not json".to_vec(), "agent-1", "malformed payload"),
        (
            "env/obs/3".into(),
            br#"{"v":99,"run":"bad-input","from":"env","msg":{}}"#.to_vec(),
            "agent-3",
            "schema version 99",
        ),
        ("edge/0/1/mix".into(), encode(run, "agent/0", &mix(0, 1.0, 5)), "agent-1", "breve has 5 values"),
        ("edge/0/1/mix".into(), encode(run, "agent/0", &mix(0, -1.0, nd)), "agent-1", "not finite and positive"),
        (
            "edge/0/1/delta".into(),
            format!(r#"{{"v":1,"run":"bad-input","from":"agent/0","msg":{{"iteration":{t},"from":0,"to":1,"body":{{"delta":{{"delta":[1e400]}}}}}}}}"#).into_bytes(),
            "agent-1",
            "malformed payload",
        ),
        (
            "env/act/2".into(),
            encode(run, "agent/2", &Action { iteration: t, step: 0, action: 99 }),
            "env-server",
            "action 99 of agent 2 outside",
        ),
        ("env/obs/4".into(), encode(run, "env", &obs(n_states + 7)), "agent-4", "outside 0.."),
        (
            format!("edge/{stranger}/1/mix"),
            encode(run, &format!("agent/{stranger}"), &mix(stranger, 1.0, nd)),
            "agent-1",
            "which is not a neighbour of 1",
        ),
        ("edge/0/1/mix".into(), encode(run, "agent/5", &mix(0, 1.0, nd)), "agent-1", "sender `agent/5` does not match the key"),
        ("env/act/11".into(), encode(run, "agent/11", &Action { iteration: t, step: 0, action: 0 }), "env-server", "no agent of this run"),
    ]
}

/// The rejection of `case` (its reason, and its key when the reason names it) is in the log
/// of the process that should have got it.
fn rejected(dir: &std::path::Path, (key, _, who, reason): &Case) -> bool {
    std::fs::read_dir(dir).unwrap().flatten().any(|e| {
        e.file_name().to_string_lossy().starts_with(who)
            && std::fs::read_to_string(e.path())
                .unwrap_or_default()
                .lines()
                .filter(|l| l.contains("rejected input") && l.contains(reason))
                .filter(|l| l.contains(key.as_str()) || !reason.contains("key"))
                .count()
                > 0
    })
}

#[test]
fn bad_input_over_zenoh_is_rejected_and_changes_nothing() {
    let _one = serial();
    let run = "bad-input";
    let dir = temp_dir(run);
    let port = free_port();
    let iterations = 150u64; // time left after the intruder (iteration 20), for a second send 2 s later
    let it = iterations.to_string();
    let common = common_args(
        &scenario_path("paper-path-planning"),
        run,
        &["--iterations", &it],
    );
    let setup = spec("paper-path-planning").build().unwrap();
    let stranger = (2..10)
        .find(|&j| !setup.graph.are_neighbours(1, j))
        .unwrap();
    let n_states = setup.env.n_states();
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "50"])];
    for i in 0..10 {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    assert!(
        procs[0].wait_log("starting", Duration::from_secs(60)),
        "the run did not start"
    );

    // The intruder: a plain Zenoh client on the same router.
    let rt = client_runtime();
    let sent = rt.block_on(async {
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let s = zenoh::open(client_config(&endpoint)).await.unwrap();
        // Learn the iteration in progress from agent 1's observations: right after step 0 of
        // episode t, agent 1 is finishing t - 1 or in t, so inputs of iteration t reach its
        // checks (not the stale-input path).
        let sub = s
            .declare_subscriber(format!("dscp/{run}/env/obs/1"))
            .await
            .unwrap();
        let next_iteration = |after: u64| {
            let sub = &sub;
            async move {
                loop {
                    let sample = tokio::time::timeout(Duration::from_secs(30), sub.recv_async())
                        .await
                        .expect("no observations seen")
                        .unwrap();
                    let v: serde_json::Value =
                        serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
                    let t = v["msg"]["iteration"].as_u64().unwrap();
                    if v["msg"]["step"] == 0 && t > after {
                        return t;
                    }
                }
            }
        };
        let t = next_iteration(20).await;
        let cases = cases(t, stranger, n_states);
        for (key, payload, _, _) in &cases {
            s.put(format!("dscp/{run}/{key}"), payload.clone())
                .await
                .unwrap();
        }
        // Once in CI all the messages to one agent were lost in transport (the router did
        // not deliver them; none reached its log), which says nothing about the checks. A
        // case that no log shows after 2 s is sent once more, for a fresh iteration.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let missing: Vec<usize> = (0..cases.len())
            .filter(|&k| !rejected(&dir, &cases[k]))
            .collect();
        let mut resent = 0;
        if !missing.is_empty() {
            let t = next_iteration(t).await;
            let fresh = self::cases(t, stranger, n_states);
            println!("{} of {} cases were not in any log after 2 s (lost in transport); sent again for iteration {t}", missing.len(), cases.len());
            for &k in &missing {
                let (key, payload, _, _) = &fresh[k];
                s.put(format!("dscp/{run}/{key}"), payload.clone()).await.unwrap();
                resent += 1;
            }
        }
        // (The close may time out if the run, and with it the router, already ended.)
        let _ = s.close().await;
        (cases, resent)
    });
    let (sent, resent) = sent;
    expect_success(&mut procs, Duration::from_secs(240));

    // Each case rejected with its key and reason, in the log of the process that got it.
    for case in &sent {
        let (key, _, who, reason) = case;
        assert!(
            rejected(&dir, case),
            "no rejection `{reason}` for {key} in the {who} log"
        );
        println!("rejected by {who}: {key}: {reason}");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results/summary.json")).unwrap())
            .unwrap();
    // Every bad input counted once, nothing else (a case sent again whose first copy did
    // arrive late counts twice).
    let dropped = summary["dropped"].as_u64().unwrap();
    let n = sent.len() as u64;
    assert!(
        dropped >= n && dropped <= n + resent,
        "{dropped} inputs counted as dropped, {n} bad ones sent ({resent} of them again)"
    );
    let expected = in_process_bits("paper-path-planning", iterations);
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        expected,
        "bad input changed the result"
    );
}
