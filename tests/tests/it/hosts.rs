//! Agent hosts (`agent --ids`): many agents in one process with one Zenoh session, edges
//! inside a host in memory, one observation and one action message per host per step. Each
//! deployment must end bit-identical to the in-process runner: hosts only, hosts mixed with
//! processes of one agent, a host killed with SIGKILL and restarted; a batch naming an agent
//! its sender does not run is refused by the env-server and by a host.

use common::model::placement::{bfs_parts, format_ids, parse_ids};
use common::protocol::wire::{ActBatch, Action, HostedAction, ObsBatch, Observation, Resend};
use dscp_tests::deploy::{
    agent_at, bin_dir, client_config, client_runtime, common_args, dscp_run_bits, env_server,
    expect_success, final_theta_bits, free_port, host_at, serial, tail, temp_dir, Proc,
};
use dscp_tests::{scenario_path, spec};
use net::codec::encode;
use std::time::Duration;

/// The env-server and one host per part of the scenario's graph (`dscp hosts` placement).
fn hosts_deployment(
    name: &str,
    run: &str,
    hosts: usize,
    overrides: &[&str],
) -> (dscp_tests::deploy::TempDir, Vec<Proc>) {
    let dir = temp_dir(run);
    let port = free_port();
    let common = common_args(&scenario_path(name), run, overrides);
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "0"])];
    let graph = spec(name).build_graph().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    for part in bfs_parts(&graph, hosts).unwrap() {
        procs.push(host_at(&dir, &common, &endpoint, &format_ids(&part), &[]));
    }
    (dir, procs)
}

fn summary(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("results/summary.json")).unwrap())
        .unwrap()
}

#[test]
fn ring_100_in_4_hosts_and_the_paper_in_3_hosts_are_bit_identical() {
    let _one = serial();
    for (name, hosts, overrides) in [
        (
            "ring-100",
            4,
            &["--iterations", "40", "--estimates", "local_push_sum"][..],
        ),
        ("paper-path-planning", 3, &["--iterations", "120"][..]),
    ] {
        let run = format!("hosts-{name}");
        let (dir, mut procs) = hosts_deployment(name, &run, hosts, overrides);
        expect_success(&mut procs, Duration::from_secs(240));
        let local = dscp_run_bits(&scenario_path(name), overrides, &dir);
        assert!(
            final_theta_bits(&dir.join("results")) == local,
            "{name} in {hosts} hosts: the final theta differs from the in-process run"
        );
        assert_eq!(summary(&dir)["dropped"], 0, "{name}: inputs rejected");
        let log = procs[0].log_text();
        assert_eq!(
            log.matches("their observations go in one batch per step")
                .count(),
            hosts,
            "{name}: the env-server did not batch for every host"
        );
        println!("{name} in {hosts} hosts: bit-identical to the in-process run");
    }
}

#[test]
fn a_mixed_deployment_is_bit_identical() {
    let _one = serial();
    let run = "hosts-mixed";
    let dir = temp_dir(run);
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let overrides = ["--iterations", "100"];
    let scenario = scenario_path("paper-path-planning");
    let common = common_args(&scenario, run, &overrides);
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "50"])];
    // Agents 0-3 in one host, 4-6 in another, 7, 8 and 9 in processes of their own.
    procs.push(host_at(&dir, &common, &endpoint, "0-3", &[]));
    procs.push(host_at(
        &dir,
        &common,
        &endpoint,
        "4-6",
        &["--publish-internal"],
    ));
    for i in 7..10 {
        procs.push(agent_at(&dir, &common, &endpoint, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(240));
    let local = dscp_run_bits(&scenario, &overrides, &dir);
    assert!(
        final_theta_bits(&dir.join("results")) == local,
        "the mixed deployment differs from the in-process run"
    );
    assert_eq!(summary(&dir)["dropped"], 0, "inputs rejected");
}

#[test]
fn a_host_killed_with_sigkill_resumes_bit_identically() {
    let _one = serial();
    let name = "paper-path-planning";
    let run = "hosts-kill";
    let overrides = ["--iterations", "200"];
    let (dir, mut procs) = hosts_deployment(name, run, 3, &overrides);
    assert!(
        procs[0].wait_log("iteration 20/200", Duration::from_secs(120)),
        "the run did not get going"
    );
    // The last host (agents 6, 8, 9) dies with all its agents at once, and comes back.
    let victim = procs.pop().unwrap();
    let ids = victim.name.trim_start_matches("agent host ").to_string();
    drop(victim); // SIGKILL
                  // What it left: one binary file of all its agents, which `agent --show-checkpoint` reads.
    let held = parse_ids(&ids).unwrap();
    let file = dir.join(format!("state/host-h{}.msgpack", held[0]));
    let out = std::process::Command::new(bin_dir().join("agent"))
        .arg("--show-checkpoint")
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "agent --show-checkpoint {}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let agents = v["agents"].as_array().unwrap();
    let in_file: Vec<usize> = agents
        .iter()
        .map(|a| a["core"]["id"].as_u64().unwrap() as usize)
        .collect();
    assert_eq!(in_file, held, "the agents of the host's checkpoint");
    assert!(
        agents
            .iter()
            .all(|a| a["core"]["completed"].as_u64().unwrap() >= 15),
        "the host's checkpoint is behind the run (the env-server was at iteration 20)"
    );
    let common = common_args(&scenario_path(name), run, &overrides);
    let endpoint = endpoint_of(&procs[0]);
    procs.push(host_at(&dir, &common, &endpoint, &ids, &[]));
    expect_success(&mut procs, Duration::from_secs(240));
    let log = procs[3].log_text();
    assert!(
        log.contains("resuming run") && log.contains(&file.display().to_string()),
        "the restarted host did not resume from its host checkpoint; log:\n{}",
        tail(&log, 3000)
    );
    let local = dscp_run_bits(&scenario_path(name), &overrides, &dir);
    assert!(
        final_theta_bits(&dir.join("results")) == local,
        "the run with a host killed and restarted differs from the in-process run"
    );
}

/// The endpoint the env-server of `p` listens on (from its command line).
fn endpoint_of(p: &Proc) -> String {
    let args = std::fs::read_to_string(format!("/proc/{}/cmdline", p.child.id())).unwrap();
    let args: Vec<&str> = args.split('\0').collect();
    let k = args.iter().position(|a| *a == "--listen").unwrap();
    args[k + 1].to_string()
}

#[test]
fn a_batch_naming_an_agent_its_sender_does_not_run_is_refused() {
    let _one = serial();
    let run = "hosts-bad-batch";
    let dir = temp_dir(run);
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let overrides = ["--iterations", "150"];
    let scenario = scenario_path("paper-path-planning");
    let common = common_args(&scenario, run, &overrides);
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "0"])];
    procs.push(host_at(&dir, &common, &endpoint, "0-4", &[]));
    procs.push(host_at(&dir, &common, &endpoint, "5-9", &[]));
    assert!(
        procs[0].wait_log("starting", Duration::from_secs(60)),
        "the run did not start"
    );
    let rt = client_runtime();
    rt.block_on(async {
        let s = zenoh::open(client_config(&endpoint)).await.unwrap();
        // Host h0 (agents 0-4) "sends" an action of agent 7; the "env" sends host h5 (agents
        // 5-9) an observation for agent 2.
        let act = ActBatch {
            acts: vec![HostedAction {
                id: 7,
                gen: 0,
                act: Action {
                    iteration: 50,
                    step: 0,
                    action: 0,
                },
            }],
        };
        let obs = ObsBatch {
            obs: vec![(
                2,
                Observation {
                    iteration: 50,
                    step: 0,
                    state: 0,
                    reward: None,
                    t1: 1,
                    t2: 1,
                    done: false,
                    features: Default::default(),
                },
            )],
        };
        for _ in 0..3 {
            s.put(
                format!("dscp/{run}/env/act/host/h0"),
                encode(run, "host/h0", &act),
            )
            .await
            .unwrap();
            s.put(
                format!("dscp/{run}/env/obs/host/h5"),
                encode(run, "env", &obs),
            )
            .await
            .unwrap();
            // A request for a host's observations from a host that is not in the run, and
            // one on h0's key signed by another sender.
            let ask = Resend {
                since: 1,
                want: None,
            };
            s.put(
                format!("dscp/{run}/resend/host/h9"),
                encode(run, "host/h9", &ask),
            )
            .await
            .unwrap();
            s.put(
                format!("dscp/{run}/resend/host/h0"),
                encode(run, "host/h5", &ask),
            )
            .await
            .unwrap();
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        let _ = s.close().await;
    });
    expect_success(&mut procs, Duration::from_secs(240));
    assert!(
        procs[0]
            .log_text()
            .contains("host `h0` sent an action of agent 7, which it does not run"),
        "the env-server did not refuse the batch:\n{}",
        dscp_tests::deploy::tail(&procs[0].log_text(), 3000)
    );
    let env_log = procs[0].log_text();
    assert!(
        env_log.contains("resend/host/h9: no agent host `h9` in this run"),
        "the env-server did not refuse a request of a host that is not in the run"
    );
    assert!(
        env_log.contains("resend/host/h0") && env_log.contains("host/h5"),
        "the env-server did not refuse h0's request signed by another sender:\n{}",
        dscp_tests::deploy::tail(&env_log, 3000)
    );
    assert!(
        procs[2]
            .log_text()
            .contains("the batch holds an observation for agent 2, which this host does not run"),
        "host h5 did not refuse the batch"
    );
    let local = dscp_run_bits(&scenario, &overrides, &dir);
    assert!(
        final_theta_bits(&dir.join("results")) == local,
        "the refused batches changed the run"
    );
}

/// The locality audit: ring-100 in 4 hosts, every message on the wire recorded by
/// `dscp-watch`. An edge between two agents of one host never goes on the wire; every edge
/// between hosts does (each direction, each kind: mix, relay, delta), so Zenoh tools see all
/// cross-host traffic; the env-server and the hosts exchange only batches (no per-agent
/// `env/obs/<i>` or `env/act/<i>`), each naming exactly the agents of its host. The hosts
/// start first and wait for the env-server: their tokens then reach it in any order (Zenoh's
/// history of tokens already there), and it must still know every host before the first step.
#[test]
fn only_the_edges_between_hosts_cross_the_wire() {
    let _one = serial();
    let (name, run) = ("ring-100", "hosts-audit");
    let overrides = ["--iterations", "15", "--estimates", "local_push_sum"];
    let dir = temp_dir(run);
    let port = free_port();
    let common = common_args(&scenario_path(name), run, &overrides);
    let record = dir.join("traffic.jsonl");
    let extra = ["--monitor-every", "0", "--expect-watchers", "1"];
    let mut procs = Vec::new();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let graph = spec(name).build_graph().unwrap();
    let parts = bfs_parts(&graph, 4).unwrap();
    let mut host_of = vec![String::new(); graph.n()];
    for part in &parts {
        for &i in part {
            host_of[i] = format!("h{}", part[0]);
        }
        procs.push(host_at(&dir, &common, &endpoint, &format_ids(part), &[]));
    }
    for p in &procs {
        assert!(
            p.wait_log("Unable to connect", Duration::from_secs(60)),
            "a host never tried to reach the env-server"
        );
    }
    procs.push(env_server(&dir, &common, port, &extra));
    procs.push(dscp_tests::deploy::watcher(&dir, run, &endpoint, &record));
    expect_success(&mut procs, Duration::from_secs(120));
    let mut crossed = std::collections::BTreeSet::new();
    let mut batches = 0;
    for line in std::fs::read_to_string(&record).unwrap().lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let key = v["key"].as_str().unwrap();
        let chunks: Vec<&str> = key.split('/').skip(2).collect();
        match chunks.as_slice() {
            ["edge", from, to, kind] => {
                let (a, b): (usize, usize) = (from.parse().unwrap(), to.parse().unwrap());
                assert!(graph.are_neighbours(a, b), "{key}: not a graph edge");
                assert_ne!(
                    host_of[a], host_of[b],
                    "{key}: an edge inside host {} on the wire",
                    host_of[a]
                );
                crossed.insert((a, b, kind.to_string()));
            }
            ["env", dir @ ("obs" | "act"), "host", h] => {
                let msg = v["payload"]["msg"].clone();
                let ids: Vec<usize> = match *dir {
                    "obs" => serde_json::from_value::<ObsBatch>(msg)
                        .unwrap()
                        .obs
                        .iter()
                        .map(|(i, _)| *i)
                        .collect(),
                    _ => serde_json::from_value::<ActBatch>(msg)
                        .unwrap()
                        .acts
                        .iter()
                        .map(|a| a.id)
                        .collect(),
                };
                assert!(
                    ids.iter().all(|&i| host_of[i] == *h),
                    "{key}: a batch naming agents of other hosts"
                );
                batches += 1;
            }
            ["env", "obs" | "act", i] => {
                panic!("{key}: a per-agent env message of agent {i} in a host")
            }
            _ => {}
        }
    }
    let cut: Vec<(usize, usize)> = (0..graph.n())
        .flat_map(|a| graph.neighbours(a).iter().map(move |&b| (a, b)))
        .filter(|&(a, b)| host_of[a] != host_of[b])
        .collect();
    assert_eq!(
        cut.len(),
        8,
        "ring-100 in 4 arcs: 4 edges between hosts, both directions"
    );
    for &(a, b) in &cut {
        for kind in ["mix", "relay", "delta"] {
            assert!(
                crossed.contains(&(a, b, kind.to_string())),
                "edge {a} -> {b} ({kind}) between hosts {} and {} never crossed the wire",
                host_of[a],
                host_of[b]
            );
        }
    }
    assert!(
        batches >= 15 * 2 * 4,
        "{batches} batches in 15 iterations of 4 hosts"
    );
    println!("{} (edge, kind) pairs between hosts on the wire (of {} directed cut edges), {batches} env batches; none inside a host", crossed.len(), cut.len());
}

/// `launch/agents.sh --hosts 3 --part ...` (the multi-machine launcher): two invocations, as on
/// two machines, start the parts of `launch/local.sh --hosts 3`'s placement; the run ends
/// bit-identical to the in-process one.
#[test]
fn agents_sh_starts_the_named_parts_of_a_host_placement() {
    let _one = serial();
    let name = "paper-path-planning";
    let run = format!("agents-sh-hosts-{}", std::process::id());
    let overrides = ["--iterations", "60"];
    let dir = temp_dir(&run);
    let port = free_port();
    let common = common_args(&scenario_path(name), &run, &overrides);
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "0"])];
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let script = root.join("launch/agents.sh").display().to_string();
    for part in ["h0,h2", "h6"] {
        let mut args = vec!["bash".to_string(), script.clone()];
        for a in [
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--hosts",
            "3",
            "--part",
            part,
        ] {
            args.push(a.to_string());
        }
        args.extend(common.iter().cloned());
        let log = dir.join(format!("agents-sh-{part}.log"));
        procs.push(Proc::spawn(
            &format!("agents.sh --part {part}"),
            "/usr/bin/env",
            &args,
            log,
        ));
    }
    expect_success(&mut procs, Duration::from_secs(240));
    let started = std::fs::read_to_string(dir.join("agents-sh-h0,h2.log")).unwrap();
    assert!(
        started.contains("agent hosts h0 (0-1,4-5) h2 (2-3,7)"),
        "agents.sh --part h0,h2: {}",
        tail(&started, 2000)
    );
    assert!(
        final_theta_bits(&dir.join("results"))
            == dscp_run_bits(&scenario_path(name), &overrides, &dir),
        "the final theta differs from the in-process run"
    );
    // (agents.sh keeps its logs under the repository's results/<run>/.)
    let _ = std::fs::remove_dir_all(root.join("results").join(&run));
}
