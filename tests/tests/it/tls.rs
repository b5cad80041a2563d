//! TLS with mutual authentication from `dscp-acl --tls`: the paper run over `tls/` endpoints
//! (user/password and ACL on top) ends bit-identical to the in-process run; a client without
//! a certificate, with one from another authority, or with an expired one from the run's own
//! authority cannot open a session, while the same client with its valid certificate can
//! (the positive control). And a relay between one agent and the router that records the
//! bytes on the wire finds none of the run's key expressions or JSON field names over TLS,
//! and finds them over plain TCP with user/password (the positive control).

use dscp_tests::deploy::{
    agent_at, bin_dir, common_args, env_server_at, expect_success, final_theta_bits, free_port,
    in_process_bits, replay_membership, serial, tail, temp_dir, theta_rows, Proc,
};
use dscp_tests::scenario_path;
use net::tls::{authority_name, Authority, ProcessFiles, Validity};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

const RUN: &str = "tls";

/// Runs `dscp-acl` for run `run` into `out`, with `--tls` when `tls` (then `endpoint` must be
/// a `tls/` one).
fn write_configs(out: &Path, run: &str, iterations: &str, endpoint: &str, tls: bool) {
    write_configs_with(out, run, iterations, endpoint, tls, &[]);
}

fn write_configs_with(
    out: &Path,
    run: &str,
    iterations: &str,
    endpoint: &str,
    tls: bool,
    extra: &[&str],
) {
    let mut cmd = std::process::Command::new(bin_dir().join("dscp-acl"));
    cmd.current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."))
        .args(["--scenario"])
        .arg(scenario_path("paper-path-planning"))
        .args(["--run", run, "--iterations", iterations])
        .args(["--listen", endpoint, "--connect", endpoint])
        .arg("--out")
        .arg(out);
    if tls {
        cmd.arg("--tls");
    }
    cmd.args(extra);
    assert!(cmd.status().unwrap().success(), "dscp-acl failed");
}

/// The paper run `run` with the configs in `acl`: the env-server listening on `endpoint`, the
/// agents connecting to it (agent 0 to `agent0_at` instead, when given).
fn deploy(
    dir: &Path,
    run: &str,
    iterations: &str,
    acl: &Path,
    endpoint: &str,
    agent0_at: Option<&str>,
) -> Vec<Proc> {
    let common = common_args(
        &scenario_path("paper-path-planning"),
        run,
        &["--iterations", iterations],
    );
    let cfg = |name: &str| acl.join(format!("{name}.json5")).display().to_string();
    let mut procs = vec![env_server_at(
        dir,
        &common,
        endpoint,
        &["--config", &cfg("env-server")],
    )];
    for i in 0..10 {
        let at = agent0_at.filter(|_| i == 0).unwrap_or(endpoint);
        procs.push(agent_at(
            dir,
            &common,
            at,
            i,
            &["--config", &cfg(&format!("agent-{i}"))],
        ));
    }
    procs
}

fn config(dir: &Path, name: &str) -> zenoh::Config {
    zenoh::Config::from_file(dir.join(format!("{name}.json5"))).unwrap()
}

/// Agent 3's config with its certificate and key replaced by `cert`, `key` (None: removed).
fn with_identity(acl: &Path, files: Option<(&Path, &Path)>) -> zenoh::Config {
    let mut c = config(acl, "agent-3");
    match files {
        Some((cert, key)) => {
            c.insert_json5(
                "transport/link/tls/connect_certificate",
                &format!("\"{}\"", cert.display()),
            )
            .unwrap();
            c.insert_json5(
                "transport/link/tls/connect_private_key",
                &format!("\"{}\"", key.display()),
            )
            .unwrap();
        }
        None => {
            c.insert_json5("transport/link/tls/connect_certificate", "null")
                .unwrap();
            c.insert_json5("transport/link/tls/connect_private_key", "null")
                .unwrap();
        }
    }
    c
}

#[test]
fn mutual_tls_run_is_bit_identical_and_refuses_clients_without_a_valid_certificate() {
    let _one = serial();
    let dir = temp_dir(RUN);
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let iterations = 100u64;
    let it = iterations.to_string();
    let acl = dir.join("acl");
    write_configs(&acl, RUN, &it, &endpoint, true);
    let tls = acl.join("tls");
    for f in [
        "ca.pem",
        "ca-key.pem",
        "env-server.pem",
        "env-server-key.pem",
        "agent-9.pem",
    ] {
        assert!(tls.join(f).is_file(), "dscp-acl --tls did not write {f}");
    }

    // Identities that must be refused: another authority's, and an expired one of the run's
    // own authority (re-made from its key, as an operator adding a process would).
    let rogue_ca = Authority::new("some other authority").unwrap();
    let hosts = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    let (cert, key) = rogue_ca
        .issue("agent-3", &hosts, Validity::default())
        .unwrap();
    let other = ProcessFiles::of(&dir, "other");
    std::fs::write(&other.cert, cert).unwrap();
    std::fs::write(&other.key, key).unwrap();
    let key_pem = std::fs::read_to_string(tls.join("ca-key.pem")).unwrap();
    let own_ca = Authority::from_key_pem(&authority_name(RUN), &key_pem).unwrap();
    let expired_validity = Validity {
        from_days: -30,
        to_days: -1,
    };
    let (cert, key) = own_ca.issue("agent-3", &hosts, expired_validity).unwrap();
    let expired = ProcessFiles::of(&dir, "expired");
    std::fs::write(&expired.cert, cert).unwrap();
    std::fs::write(&expired.key, key).unwrap();
    // The positive control of the re-made authority: a valid certificate from it opens.
    let (cert, key) = own_ca
        .issue("agent-3", &hosts, Validity::default())
        .unwrap();
    let reissued = ProcessFiles::of(&dir, "reissued");
    std::fs::write(&reissued.cert, cert).unwrap();
    std::fs::write(&reissued.key, key).unwrap();

    // The env-server listens on the tls/ endpoint only: every agent that joins went through
    // the TLS handshake with its certificate.
    let mut procs = deploy(&dir, RUN, &it, &acl, &endpoint, None);
    assert!(
        procs[0].wait_log("starting", Duration::from_secs(60)),
        "the run over TLS did not start: {}",
        procs[0].log_text()
    );

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let open = |c: zenoh::Config| async move {
            match tokio::time::timeout(Duration::from_secs(10), zenoh::open(c)).await {
                Ok(Ok(s)) => {
                    let _ = s.close().await;
                    true
                }
                Ok(Err(e)) => {
                    println!("open refused: {e}");
                    false
                }
                Err(_) => {
                    println!("open timed out");
                    false
                }
            }
        };
        assert!(
            open(config(&acl, "agent-3")).await,
            "agent 3's own config was refused: the checks prove nothing"
        );
        assert!(
            !open(with_identity(&acl, None)).await,
            "a client without a certificate opened a session"
        );
        assert!(
            !open(with_identity(&acl, Some((&other.cert, &other.key)))).await,
            "a client with another authority's certificate opened a session"
        );
        assert!(
            !open(with_identity(&acl, Some((&expired.cert, &expired.key)))).await,
            "a client with an expired certificate opened a session"
        );
        assert!(
            open(with_identity(&acl, Some((&reissued.cert, &reissued.key)))).await,
            "a valid certificate of the run's authority was refused: the checks prove nothing"
        );
        println!(
            "refused: no certificate, another authority's, an expired one; accepted: a valid one"
        );
    });

    expect_success(&mut procs, Duration::from_secs(240));
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        in_process_bits("paper-path-planning", iterations),
        "the run over TLS differs from the in-process run"
    );
}

/// A live join in the authenticated deployment: `dscp-acl --tls --spares 1` provisions
/// agent 10 (user/password, ACL rules, a certificate) before it is in the graph; started
/// mid-run with `--join --neighbours 3,7` and its own config, it is admitted, and the run
/// ends bit-identical to the in-process replay of its membership log.
#[test]
fn a_spare_identity_joins_the_running_deployment_over_mutual_tls() {
    let _one = serial();
    let run = "tls-join";
    let dir = temp_dir(run);
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let it = "200";
    let acl = dir.join("acl");
    write_configs_with(&acl, run, it, &endpoint, true, &["--spares", "1"]);
    assert!(acl.join("agent-10.json5").is_file() && acl.join("tls/agent-10.pem").is_file());
    let mut procs = deploy(&dir, run, it, &acl, &endpoint, None);
    assert!(
        procs[0].wait_log("env-server: iteration", Duration::from_secs(60)),
        "the run over TLS did not start: {}",
        tail(&procs[0].log_text(), 3000)
    );
    let common = common_args(
        &scenario_path("paper-path-planning"),
        run,
        &["--iterations", it],
    );
    let cfg = acl.join("agent-10.json5").display().to_string();
    procs.push(agent_at(
        &dir,
        &common,
        &endpoint,
        10,
        &["--config", &cfg, "--join", "--neighbours", "3,7"],
    ));
    expect_success(&mut procs, Duration::from_secs(240));
    let results = dir.join("results");
    let log = results.join("membership.jsonl");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(
        text.contains("agent 10 joined"),
        "membership.jsonl:\n{text}"
    );
    let file = dir.join("scenario.json");
    let mut sp = dscp_tests::spec("paper-path-planning");
    sp.iterations = 200;
    std::fs::write(&file, sp.to_json_pretty()).unwrap();
    let replay = replay_membership(&file, &log, &dir, 20);
    assert!(
        theta_rows(&results) == theta_rows(&replay),
        "the run over TLS with a join differs from the replay of its log"
    );
    println!("agent 10 joined over mutual TLS; bit-identical to the replay");
}

/// A TCP relay on 127.0.0.1 that forwards every connection to `to` and records the bytes of
/// both directions: what an eavesdropper on the link between one agent and the router sees.
struct Recorder {
    port: u16,
    bytes: Arc<Mutex<Vec<u8>>>,
}

fn recorder(to: u16) -> Recorder {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let bytes = Arc::new(Mutex::new(Vec::new()));
    let record = bytes.clone();
    std::thread::spawn(move || {
        for client in listener.incoming().flatten() {
            let Ok(server) = TcpStream::connect(("127.0.0.1", to)) else {
                continue;
            };
            for (mut from, mut into) in [
                (client.try_clone().unwrap(), server.try_clone().unwrap()),
                (server, client),
            ] {
                let record = record.clone();
                std::thread::spawn(move || {
                    let mut buf = [0u8; 16384];
                    while let Ok(n) = from.read(&mut buf) {
                        if n == 0 || into.write_all(&buf[..n]).is_err() {
                            break;
                        }
                        record.lock().unwrap().extend_from_slice(&buf[..n]);
                    }
                    let _ = into.shutdown(std::net::Shutdown::Write);
                });
            }
        }
    });
    Recorder { port, bytes }
}

/// A short authenticated run (`dscp-acl` configs: user/password and ACL, plus mTLS when
/// `tls`) in which agent 0 reaches the router through a `Recorder`; returns the recorded
/// bytes and the run's folder.
fn recorded_run(tls: bool, iterations: u64) -> (Vec<u8>, dscp_tests::deploy::TempDir) {
    let run = if tls { "wire-tls" } else { "wire-tcp" };
    let scheme = if tls { "tls" } else { "tcp" };
    let dir = temp_dir(run);
    let port = free_port();
    let endpoint = format!("{scheme}/127.0.0.1:{port}");
    let it = iterations.to_string();
    let acl = dir.join("acl");
    write_configs(&acl, run, &it, &endpoint, tls);
    let relay = recorder(port);
    let via_relay = format!("{scheme}/127.0.0.1:{}", relay.port);
    let mut procs = deploy(&dir, run, &it, &acl, &endpoint, Some(&via_relay));
    expect_success(&mut procs, Duration::from_secs(240));
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        in_process_bits("paper-path-planning", iterations),
        "the {scheme} run through the recorder differs from the in-process run"
    );
    let bytes = relay.bytes.lock().unwrap().clone();
    (bytes, dir)
}

/// What must not cross an untrusted network in clear: the run's key expressions (agent 0's
/// own keys) and the JSON field names of the wire types.
fn clear_text_found(bytes: &[u8], run: &str) -> Vec<String> {
    let needles = [
        format!("dscp/{run}/env/obs/0"),
        format!("dscp/{run}/edge/"),
        format!("\"run\":\"{run}\""),
        "\"from\":".to_string(),
        "\"msg\":".to_string(),
    ];
    needles
        .into_iter()
        .filter(|n| bytes.windows(n.len()).any(|w| w == n.as_bytes()))
        .collect()
}

#[test]
fn tls_leaves_no_key_expression_or_field_name_on_the_wire() {
    let _one = serial();
    let iterations = 30;
    let (plain, _) = recorded_run(false, iterations);
    let found = clear_text_found(&plain, "wire-tcp");
    println!(
        "plain TCP with user/password: {} bytes recorded, in clear: {found:?}",
        plain.len()
    );
    assert_eq!(
        found.len(),
        5,
        "the positive control failed: the recorder should see every needle in clear over TCP"
    );
    let (tls, _) = recorded_run(true, iterations);
    let found = clear_text_found(&tls, "wire-tls");
    println!(
        "mutual TLS: {} bytes recorded, in clear: {found:?}",
        tls.len()
    );
    assert!(
        tls.len() > plain.len() / 2,
        "the recorder saw too little of the TLS run ({} bytes) to tell",
        tls.len()
    );
    assert!(
        found.is_empty(),
        "over TLS the wire shows {found:?} in clear"
    );
}

/// Agent hosts in the authenticated deployment: `dscp-acl --tls --hosts 3` writes one identity
/// per host (its ACL the union of its agents' and its batch keys, a certificate of its own);
/// the paper scenario in 3 hosts over mutual TLS ends bit-identical to the in-process run, and
/// host h0's identity cannot speak for another host: a batch it puts on another host's key
/// never reaches the env-server, while the same batch on its own key does (the positive
/// control: refused there for naming agent 99, which h0 does not run).
#[test]
fn agent_hosts_run_over_mutual_tls_with_an_identity_per_host() {
    use common::model::placement::{bfs_parts, format_ids};
    use common::protocol::wire::{ActBatch, Action, HostedAction};
    let _one = serial();
    let run = "tls-hosts";
    let dir = temp_dir(run);
    let port = free_port();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let (iterations, it) = (200u64, "200");
    let acl = dir.join("acl");
    write_configs_with(&acl, run, it, &endpoint, true, &["--hosts", "3"]);
    let scenario = scenario_path("paper-path-planning");
    let common = common_args(&scenario, run, &["--iterations", it]);
    let cfg = |name: &str| acl.join(format!("{name}.json5")).display().to_string();
    let env_args = ["--config", &cfg("env-server"), "--monitor-every", "0"];
    let mut procs = vec![env_server_at(&dir, &common, &endpoint, &env_args)];
    let graph = dscp_tests::spec("paper-path-planning")
        .build_graph()
        .unwrap();
    let parts = bfs_parts(&graph, 3).unwrap();
    for p in &parts {
        assert!(acl
            .join("tls")
            .join(format!("host-h{}.pem", p[0]))
            .is_file());
        let own = cfg(&format!("host-h{}", p[0]));
        let ids = format_ids(p);
        procs.push(dscp_tests::deploy::host_at(
            &dir,
            &common,
            &endpoint,
            &ids,
            &["--config", &own],
        ));
    }
    assert!(
        procs[0].wait_log("starting", Duration::from_secs(60)),
        "the run over TLS with hosts did not start: {}",
        tail(&procs[0].log_text(), 3000)
    );
    let other = format!("h{}", parts[2][0]);
    let batch = ActBatch {
        acts: vec![HostedAction {
            id: 99,
            gen: 0,
            act: Action {
                iteration: 50,
                step: 0,
                action: 0,
            },
        }],
    };
    dscp_tests::deploy::client_runtime().block_on(async {
        let s = zenoh::open(config(&acl, "host-h0")).await.unwrap();
        for _ in 0..3 {
            for h in ["h0", other.as_str()] {
                let from = format!("host/{h}");
                s.put(
                    format!("dscp/{run}/env/act/host/{h}"),
                    net::codec::encode(run, &from, &batch),
                )
                .await
                .unwrap();
            }
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        let _ = s.close().await;
    });
    expect_success(&mut procs, Duration::from_secs(240));
    let env_log = procs[0].log_text();
    assert!(
        env_log.contains("host `h0` sent an action of agent 99"),
        "h0's identity could not reach the env-server on its own key: the check proves nothing"
    );
    assert!(
        !env_log.contains(&format!("host `{other}` sent an action of agent 99")),
        "h0's identity put a batch on host {other}'s key past the ACL"
    );
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        in_process_bits("paper-path-planning", iterations),
        "the paper in 3 hosts over TLS differs from the in-process run"
    );
}
