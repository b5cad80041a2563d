//! Starting real deployments (env-server, agent processes, recorders) from tests. The release
//! binaries are built on first use with the cargo that runs the tests; every child is killed
//! when its handle drops, and every wait is bounded.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

/// The folder of the release binaries (built once per test process).
pub fn bin_dir() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        // target/release/deps/<test> -> target/release
        let exe = std::env::current_exe().expect("test executable");
        let dir = exe
            .parent()
            .and_then(Path::parent)
            .expect("target/<profile>")
            .to_path_buf();
        // DSCP_PREBUILT=1: the binaries are built already (a timing run of the test binary
        // alone, e.g. with RUSTC_BOOTSTRAP=1 for libtest's --report-time, which would make
        // the nested cargo build everything again).
        if std::env::var_os("DSCP_PREBUILT").is_some_and(|v| v == "1") {
            return dir;
        }
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        // The same selection as `cargo test --workspace` builds (all targets): a narrower
        // one unifies dependency features differently and rebuilds zenoh for minutes.
        let mut build = Command::new(cargo);
        // Without the variables cargo sets for this test process: ring's build script reruns
        // when CARGO_MANIFEST_DIR changes, and with it ring, rustls, zenoh and every crate
        // above them were rebuilt (minutes) by this nested build, then again by the next
        // top-level one.
        for (k, _) in std::env::vars_os() {
            let k = k.to_string_lossy().into_owned();
            let set_by_cargo = k.starts_with("CARGO_PKG_")
                || k.starts_with("CARGO_BIN_EXE_")
                || matches!(
                    k.as_str(),
                    "CARGO_MANIFEST_DIR"
                        | "CARGO_MANIFEST_PATH"
                        | "CARGO_CRATE_NAME"
                        | "CARGO_BIN_NAME"
                        | "CARGO_PRIMARY_PACKAGE"
                        | "CARGO_TARGET_TMPDIR"
                        | "OUT_DIR"
                );
            if set_by_cargo {
                build.env_remove(&k);
            }
        }
        let status = build
            .args(["build", "--release", "--workspace", "--all-targets"])
            .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."))
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building the deployment binaries failed");
        dir
    })
    .clone()
}

/// One deployment at a time: they share the 2 cores and would slow each other down.
pub fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Waits for `child` to exit, at most `timeout`; None if it is still running then.
pub fn wait_child(child: &mut Child, timeout: Duration) -> Option<ExitStatus> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(s) = child.try_wait().expect("try_wait") {
            return Some(s);
        }
        if Instant::now() >= deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A child process with its log file; killed on drop.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn spawn(name: &str, program: &str, args: &[String], log: PathBuf) -> Proc {
        Proc::spawn_with_env(name, program, args, log, &[])
    }

    /// `spawn` with environment variables set (the test faults of docs/TESTING.md).
    pub fn spawn_with_env(
        name: &str,
        program: &str,
        args: &[String],
        log: PathBuf,
        env: &[(&str, &str)],
    ) -> Proc {
        let file = std::fs::File::create(&log).expect("log file");
        let child = Command::new(bin_dir().join(program))
            .args(args)
            .envs(env.iter().copied())
            .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."))
            .env("RUST_LOG", "info")
            .env(
                "ZENOH_RUNTIME",
                "(rx:(worker_threads:1),app:(worker_threads:1))",
            )
            .stdout(file.try_clone().expect("log file"))
            .stderr(file)
            .stdin(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {program}: {e}"));
        Proc {
            name: name.to_string(),
            child,
            log,
        }
    }

    /// Waits for the exit, at most `timeout`; None if it is still running then.
    pub fn wait_for(&mut self, timeout: Duration) -> Option<ExitStatus> {
        wait_child(&mut self.child, timeout)
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits until the log contains `needle`, at most `timeout`.
    pub fn wait_log(&self, needle: &str, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if self.log_text().contains(needle) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A fresh folder under the system temp dir, removed when the handle drops, unless the test
/// is failing (its files are then kept to read: the folder's path is in the test's output).
pub fn temp_dir(tag: &str) -> TempDir {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let dir = std::env::temp_dir().join(format!("dscp-{tag}-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    TempDir(dir)
}

/// The folder of `temp_dir`; reads as a `Path`.
#[derive(Debug)]
pub struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept for the failing test: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A free TCP port on loopback (bound and released; a race is unlikely within one test).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("bind")
        .local_addr()
        .expect("addr")
        .port()
}

/// The flags every process of one deployment shares.
pub fn common_args(scenario: &Path, run: &str, overrides: &[&str]) -> Vec<String> {
    let mut a = vec![
        "--scenario".to_string(),
        scenario.display().to_string(),
        "--run".to_string(),
        run.to_string(),
    ];
    a.extend(overrides.iter().map(|s| s.to_string()));
    a
}

pub fn env_server(dir: &Path, common: &[String], port: u16, extra: &[&str]) -> Proc {
    env_server_at(dir, common, &format!("tcp/127.0.0.1:{port}"), extra)
}

/// The env-server listening on `endpoint` only (e.g. `tls/127.0.0.1:P`).
pub fn env_server_at(dir: &Path, common: &[String], endpoint: &str, extra: &[&str]) -> Proc {
    env_server_with_env(dir, common, endpoint, extra, &[])
}

/// `env_server_at` with environment variables set (the test faults of docs/TESTING.md).
pub fn env_server_with_env(
    dir: &Path,
    common: &[String],
    endpoint: &str,
    extra: &[&str],
    env: &[(&str, &str)],
) -> Proc {
    let mut args = common.to_vec();
    args.extend([
        "--listen".into(),
        endpoint.to_string(),
        "--out".into(),
        dir.join("results").display().to_string(),
    ]);
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn_with_env(
        "env-server",
        "env-server",
        &args,
        dir.join("env-server.log"),
        env,
    )
}

pub fn agent(dir: &Path, common: &[String], port: u16, id: usize, extra: &[&str]) -> Proc {
    agent_at(dir, common, &format!("tcp/127.0.0.1:{port}"), id, extra)
}

/// Agent `id` connecting to `endpoint` only.
pub fn agent_at(dir: &Path, common: &[String], endpoint: &str, id: usize, extra: &[&str]) -> Proc {
    agent_with_env(dir, common, endpoint, id, extra, &[])
}

/// `agent_at` with environment variables set.
pub fn agent_with_env(
    dir: &Path,
    common: &[String],
    endpoint: &str,
    id: usize,
    extra: &[&str],
    env: &[(&str, &str)],
) -> Proc {
    let mut args = vec!["--id".to_string(), id.to_string()];
    args.extend(common.iter().cloned());
    args.extend(["--connect".into(), endpoint.to_string()]);
    if !extra.contains(&"--state") {
        args.extend([
            "--state".into(),
            dir.join("state")
                .join(format!("agent-{id}.json"))
                .display()
                .to_string(),
        ]);
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn_with_env(
        &format!("agent {id}"),
        "agent",
        &args,
        dir.join(format!("agent-{id}-{}.log", free_port())),
        env,
    )
}

/// An agent host running `ids` (`agent --ids`, checkpoints in `<dir>/state/`), connecting
/// to `endpoint` only.
pub fn host_at(dir: &Path, common: &[String], endpoint: &str, ids: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["--ids".to_string(), ids.to_string()];
    args.extend(common.iter().cloned());
    args.extend(["--connect".into(), endpoint.to_string()]);
    args.extend(["--state".into(), dir.join("state").display().to_string()]);
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::spawn(
        &format!("agent host {ids}"),
        "agent",
        &args,
        dir.join(format!("host-{ids}-{}.log", free_port())),
    )
}

/// `dscp-watch` recording every message of run `run` (reached at `endpoint`) into `record`
/// (the env-server waits for it with `--expect-watchers 1`).
pub fn watcher(dir: &Path, run: &str, endpoint: &str, record: &Path) -> Proc {
    Proc::spawn(
        "watch",
        "dscp-watch",
        &[
            "--run".into(),
            run.into(),
            "--connect".into(),
            endpoint.to_string(),
            "--out".into(),
            record.display().to_string(),
        ],
        dir.join("watch.log"),
    )
}

/// The final theta bits of `dscp run SCENARIO OVERRIDES` (the in-process runner) into
/// `<dir>/in-process`.
pub fn dscp_run_bits(scenario: &Path, overrides: &[&str], dir: &Path) -> Vec<u64> {
    let out = dir.join("in-process");
    let status = Command::new(bin_dir().join("dscp"))
        .arg("run")
        .arg(scenario)
        .args(overrides)
        .args(["--eval-every", "1000000", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .status()
        .expect("dscp runs");
    assert!(status.success(), "dscp run {} failed", scenario.display());
    final_theta_bits(&out)
}

/// Waits for every process to exit successfully within `timeout`, or panics with the logs.
pub fn expect_success(procs: &mut [Proc], timeout: Duration) {
    let deadline = Instant::now() + timeout;
    for p in procs.iter_mut() {
        let left = deadline.saturating_duration_since(Instant::now());
        match p.wait_for(left) {
            Some(s) if s.success() => {}
            other => panic!(
                "{} ended with {other:?}; log:\n{}",
                p.name,
                tail(&p.log_text(), 3000)
            ),
        }
    }
}

pub fn tail(s: &str, max: usize) -> &str {
    let start = s.len().saturating_sub(max);
    let start = (start..s.len())
        .find(|&i| s.is_char_boundary(i))
        .unwrap_or(s.len());
    &s[start..]
}

/// The final theta of a run folder, row by row, as f64 bits.
pub fn theta_rows(results: &Path) -> Vec<Vec<u64>> {
    let text = std::fs::read_to_string(results.join("final_theta.json")).expect("final_theta.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    let rows: Vec<Vec<f64>> = serde_json::from_value(v["theta"].clone()).expect("theta rows");
    rows.iter()
        .map(|r| r.iter().map(|x| x.to_bits()).collect())
        .collect()
}

/// metrics.csv rows without the wall-time column, keyed by iteration.
pub fn metrics_rows(results: &Path) -> Vec<(u64, Vec<String>)> {
    let text = std::fs::read_to_string(results.join("metrics.csv")).expect("metrics.csv");
    text.lines()
        .skip(1)
        .map(|l| {
            let mut cols: Vec<String> = l.split(',').map(str::to_string).collect();
            cols.remove(4); // wall_time_s
            (cols[0].parse().expect("iteration"), cols)
        })
        .collect()
}

/// `dscp run --membership` of a recorded log, into `<dir>/replay`, evaluated every `every`
/// iterations (the deployment's `--monitor-every`).
pub fn replay_membership(
    scenario: &Path,
    log: &Path,
    dir: &Path,
    every: u64,
) -> std::path::PathBuf {
    let replay = dir.join("replay");
    let out = Command::new(bin_dir().join("dscp"))
        .args(["run", scenario.to_str().unwrap(), "--eval-every"])
        .arg(every.to_string())
        .arg("--membership")
        .arg(log)
        .arg("--out")
        .arg(&replay)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "dscp run: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    replay
}

/// The final theta of a run folder, as f64 bits.
pub fn final_theta_bits(results: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(results.join("final_theta.json")).expect("final_theta.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    let rows: Vec<Vec<f64>> = serde_json::from_value(v["theta"].clone()).expect("theta rows");
    rows.concat().iter().map(|x| x.to_bits()).collect()
}

/// The final theta bits of the uninterrupted in-process run of a scenario for `iterations`.
pub fn in_process_bits(name: &str, iterations: u64) -> Vec<u64> {
    let mut sp = crate::spec(name);
    sp.iterations = iterations;
    let mut sim =
        common::run::sim::InProcess::new(std::sync::Arc::new(sp.build().expect("scenario")));
    for _ in 0..iterations {
        sim.run_iteration().expect("in-process run");
    }
    crate::theta_bits(&sim)
}

/// The paper scenario for `iterations` written into a fresh folder for run `run`, and its
/// env-server (with `env_extra`): the folder, the scenario file, the port, the processes'
/// common arguments, the scenario, the env-server.
fn paper_env(
    run: &str,
    iterations: u64,
    env_extra: &[&str],
) -> (
    TempDir,
    PathBuf,
    u16,
    Vec<String>,
    common::protocol::scenario::ScenarioSpec,
    Proc,
) {
    let mut sp = crate::spec("paper-path-planning");
    sp.iterations = iterations;
    let dir = temp_dir(run);
    let file = dir.join("scenario.json");
    std::fs::write(&file, sp.to_json_pretty()).expect("scenario file");
    let port = free_port();
    let common = common_args(&file, run, &[]);
    let env = env_server(&dir, &common, port, env_extra);
    (dir, file, port, common, sp, env)
}

/// A deployment of the paper scenario for `iterations` as run `run`: its folder, the scenario
/// file written there, the port, the processes' common arguments, and the env-server (with
/// `env_extra`) followed by agents 0..10 (agent i with `agent_extra(i)`).
pub fn paper_deployment(
    run: &str,
    iterations: u64,
    env_extra: &[&str],
    agent_extra: impl Fn(usize) -> Vec<String>,
) -> (TempDir, PathBuf, u16, Vec<String>, Vec<Proc>) {
    let (dir, file, port, common, _, env) = paper_env(run, iterations, env_extra);
    let mut procs = vec![env];
    for i in 0..10 {
        let extra = agent_extra(i);
        let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
        procs.push(agent(&dir, &common, port, i, &extra));
    }
    (dir, file, port, common, procs)
}

/// The paper scenario for `iterations` deployed as run `run` in `hosts` agent hosts (the
/// `dscp hosts` placement): its folder, the scenario file, the env-server's endpoint, the
/// processes' common arguments, and the env-server (with `env_extra`) followed by one host
/// per part (part h with `host_extra(h)`), each named `agent host <ids>`.
pub fn paper_hosts_deployment(
    run: &str,
    iterations: u64,
    hosts: usize,
    env_extra: &[&str],
    host_extra: impl Fn(usize) -> Vec<String>,
) -> (TempDir, PathBuf, String, Vec<String>, Vec<Proc>) {
    let (dir, file, port, common, sp, env) = paper_env(run, iterations, env_extra);
    let mut procs = vec![env];
    let graph = sp.build_graph().expect("graph");
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let parts = common::model::placement::bfs_parts(&graph, hosts).expect("placement");
    for (h, part) in parts.iter().enumerate() {
        let extra = host_extra(h);
        let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
        let ids = common::model::placement::format_ids(part);
        procs.push(host_at(&dir, &common, &endpoint, &ids, &extra));
    }
    (dir, file, endpoint, common, procs)
}

/// After an eviction: every metrics.csv row the deployment wrote equals the replay's, at
/// most one replayed row is missing (a monitor point whose report the evicted agent never
/// sent), and the last row is of iteration `last`. Returns how many rows were compared.
pub fn assert_metrics_match_replay_but_one(results: &Path, replay: &Path, last: u64) -> usize {
    let (dm, lm) = (metrics_rows(results), metrics_rows(replay));
    for (t, row) in &dm {
        let other = lm.iter().find(|(u, _)| u == t).map(|(_, r)| r);
        assert_eq!(Some(row), other, "metrics.csv row of iteration {t}");
    }
    assert!(
        dm.len() + 1 >= lm.len(),
        "{} rows deployed, {} replayed",
        dm.len(),
        lm.len()
    );
    assert_eq!(dm.last().map(|r| r.0), Some(last), "the last metrics row");
    dm.len()
}

/// Waits for `p` to fail (60 s at most) with `needle` in its log: a refused comeback or join.
pub fn expect_refusal(p: &mut Proc, needle: &str) {
    let status = p.wait_for(Duration::from_secs(60));
    let text = p.log_text();
    assert!(
        status.is_some_and(|s| !s.success()) && text.contains(needle),
        "{} ended with {status:?}, expected a refusal naming `{needle}`; log:\n{}",
        p.name,
        tail(&text, 3000)
    );
}

/// The second epoch of a paper-scenario run's membership.jsonl (10 agents): asserts that the
/// run has two epochs, that the second holds every agent but `gone` and that its cause
/// contains `cause`; returns its first iteration.
pub fn second_epoch(results: &Path, gone: &[usize], cause: &str) -> u64 {
    let log = std::fs::read_to_string(results.join("membership.jsonl")).expect("membership.jsonl");
    let m = common::protocol::membership::Membership::from_jsonl(&log, "membership.jsonl")
        .expect("membership.jsonl");
    assert_eq!(m.epochs().len(), 2, "membership.jsonl:\n{log}");
    let e = &m.epochs()[1];
    assert!(
        e.members.len() == 10 - gone.len()
            && gone.iter().all(|&i| !e.is_member(i))
            && e.cause.contains(cause),
        "the second epoch should remove {gone:?} ({cause}); membership.jsonl:\n{log}"
    );
    e.first
}

/// A tokio runtime for a test's own Zenoh client (one worker, like the processes').
pub fn client_runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("a tokio runtime")
}

/// The config of a plain Zenoh client (no scouting) that connects to `endpoint` only.
pub fn client_config(endpoint: &str) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").expect("mode");
    c.insert_json5("scouting/multicast/enabled", "false")
        .expect("scouting");
    c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]"))
        .expect("endpoints");
    c
}

/// The flags of seeded faults on the wire (`--faults` in the launcher): 0.5% of messages
/// lost, 1% copied, 1% delayed, a 0.1 s first resend timer, and the process's fault seed.
pub fn fault_flags(seed: u64) -> Vec<String> {
    let flags = [
        "--fault-drop",
        "0.005",
        "--fault-duplicate",
        "0.01",
        "--fault-delay",
        "0.01",
        "--resend-after",
        "0.1",
        "--fault-seed",
    ];
    let mut v: Vec<String> = flags.iter().map(|s| s.to_string()).collect();
    v.push(seed.to_string());
    v
}

/// (lost, duplicated, delayed): the faults injected by every process whose log is in `dir`
/// (each says `faults injected: N lost, N duplicated, N delayed` when it ends).
pub fn injected_faults(dir: &Path) -> (u64, u64, u64) {
    let logs: String = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| std::fs::read_to_string(e.path()).unwrap_or_default())
                .collect()
        })
        .unwrap_or_default();
    let count = |what: &str| -> u64 {
        logs.lines()
            .filter_map(|l| l.split("faults injected: ").nth(1))
            .map(|rest| {
                rest.split([',', ';'])
                    .find(|p| p.contains(what))
                    .and_then(|p| p.split_whitespace().next())
                    .and_then(|n| n.parse::<u64>().ok())
                    .unwrap_or(0)
            })
            .sum()
    };
    (count("lost"), count("duplicated"), count("delayed"))
}
