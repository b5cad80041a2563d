//! A transition model served over Zenoh (`"kind": "served"`, `common::protocol::served`, docs/PROBLEMS.md "Bring
//! your own problem"): the env-server asks the model each step and keeps every random draw,
//! so a model that spends the offered uniforms as the built-in ones do is bit-identical to
//! them: in process (the model answered by `served::reference_answer`, with correlated
//! crashes) and deployed with the Python server tools/serve_model.py. A model that answers
//! late, wrongly shaped, with an error or not at all stops the run with a clear error within
//! its timeout. The Monte Carlo J of the episodes (metrics.csv `J_mc`) is checked against the
//! exact J.

use common::learn::exact::Exact;
use common::model::env::served::ServedEnvSpec;
use common::model::params::Params;
use common::model::rng::{self, Who};
use common::protocol::env_core::{EnvCore, EnvInput, EnvOutput};
use common::protocol::scenario::{no_custom_env, EnvSpec, ScenarioSpec};
use common::protocol::served::{check_reply, reference_answer, ModelQuery};
use common::protocol::wire::{Action, Peer};
use common::run::sim::{Crash, InProcess};
use dscp_tests::deploy::{
    agent, common_args, env_server, expect_success, final_theta_bits, free_port, serial, tail,
    temp_dir, Proc,
};
use dscp_tests::{param_bits, spec};
use rand::Rng;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// `base` with its environment replaced by a served one of the same sizes.
pub fn served(base: &ScenarioSpec) -> ScenarioSpec {
    let setup = base.build().unwrap();
    let mut sp = base.clone();
    sp.environment = EnvSpec::Served(ServedEnvSpec {
        valid_actions: None,
        n_states: Some(setup.env.n_states()),
        n_features: None,
        n_actions: setup.env.n_actions(),
        reward_bound: setup.env.reward_bound(),
        uniforms: None,
        params: serde_json::Value::Null,
    });
    sp
}

/// The served twin of `base` run in process, its model answered by the built-in environment.
fn served_sim(base: &ScenarioSpec) -> InProcess {
    let builtin = Arc::new(base.build().unwrap());
    let setup = Arc::new(served(base).build_with(no_custom_env).unwrap());
    let mut sim = InProcess::new(setup);
    sim.set_model(Arc::new(move |q: &ModelQuery| {
        Ok(reference_answer(builtin.env.as_ref(), q))
    }));
    sim
}

fn builtin_bits(base: &ScenarioSpec, iterations: u64) -> Vec<u64> {
    let mut sim = InProcess::new(Arc::new(base.build().unwrap()));
    sim.run_to(iterations).unwrap();
    param_bits(&sim.thetas())
}

#[test]
fn a_served_model_is_bit_identical_to_the_built_in_one_in_process() {
    // The paper scenario (deterministic moves, random starts) and the sensor example
    // (random energy harvesting: uniforms spent on transitions every step).
    for (name, iterations) in [("paper-path-planning", 300), ("sensor-scheduling", 300)] {
        let base = spec(name);
        let mut sim = served_sim(&base);
        sim.run_to(iterations).unwrap();
        assert_eq!(
            param_bits(&sim.thetas()),
            builtin_bits(&base, iterations),
            "{name}: the served run differs from the built-in one"
        );
        println!("{name}: served and built-in bit-identical after {iterations} iterations");
    }
}

#[test]
fn a_served_model_survives_correlated_crashes_bit_identically() {
    // The env-server restores a served episode from the answers in its checkpoint, not by
    // asking the model again: crash it with groups of agents at random messages.
    let base = spec("sensor-scheduling");
    let n = base.build().unwrap().n();
    crash_cases(
        &|| served_sim(&base),
        &builtin_bits(&base, 20),
        20,
        n,
        24,
        3,
    );
}

/// `cases` runs of `make()` to `iterations`, each with the env and a group of agents (all of
/// them, or one) crashed together at a random message and delivery reordered: each must end
/// with the bits `reference` (stream `tag` picks the crash points).
pub fn crash_cases(
    make: &dyn Fn() -> InProcess,
    reference: &[u64],
    iterations: u64,
    n: usize,
    cases: u64,
    tag: u64,
) {
    let mut clean = make();
    clean.run_to(iterations).unwrap();
    let messages = clean.stats().messages;
    for case in 0..cases {
        let mut r = rng::stream(case, Who::Graph, tag);
        let at = r.random_range(1..messages);
        let mut who = vec![Peer::Env];
        if case % 2 == 0 {
            who.extend((0..n).map(Peer::Agent));
        } else {
            who.push(Peer::Agent(r.random_range(0..n)));
        }
        let mut sim = make();
        sim.set_reorder(Some(case));
        sim.set_crashes(
            who.iter()
                .map(|&who| Crash {
                    after_messages: at,
                    who,
                })
                .collect(),
        );
        sim.run_to(iterations)
            .unwrap_or_else(|e| panic!("case {case}: {who:?} crashed at message {at}: {e}"));
        assert_eq!(
            sim.stats().restarts,
            who.len() as u64,
            "case {case}: no crash"
        );
        assert_eq!(
            param_bits(&sim.thetas()),
            reference,
            "case {case}: {who:?} crashed at message {at}: the result differs"
        );
    }
}

#[test]
fn in_process_commands_refuse_a_served_scenario() {
    let e = served(&spec("paper-path-planning"))
        .build()
        .err()
        .expect("refused")
        .to_string();
    println!("{e}");
    assert!(
        e.contains("environment.kind") && e.contains("served") && e.contains("`dscp run` (--model"),
        "{e}"
    );
    let mut sim = InProcess::new(Arc::new(
        served(&spec("paper-path-planning"))
            .build_with(no_custom_env)
            .unwrap(),
    ));
    let e = sim.run_iteration().expect_err("no model");
    assert!(e.contains("no model is set"), "{e}");
}

#[test]
#[allow(clippy::type_complexity)]
fn wrongly_shaped_answers_are_refused_naming_the_field_and_the_agent() {
    let base = spec("paper-path-planning");
    let builtin = base.build().unwrap();
    let setup = served(&base).build_with(no_custom_env).unwrap();
    let m = setup.env.served().unwrap();
    let q = ModelQuery {
        iteration: 3,
        step: 2,
        states: vec![0; 10],
        actions: vec![1; 10],
        uniforms: vec![0.5; 10],
        epoch: None,
        universe: None,
    };
    let good = reference_answer(builtin.env.as_ref(), &q);
    check_reply(m, &q, &good).unwrap();
    let cases: Vec<(&str, Box<dyn Fn(&mut common::protocol::served::ModelReply)>)> = vec![
        (
            "field `rewards` has 9 values, expected 10",
            Box::new(|r| {
                r.rewards.pop();
            }),
        ),
        ("field `next` has 11 states", Box::new(|r| r.next.push(0))),
        (
            "field `next[4]`: agent 4's state 13 is outside 0..13",
            Box::new(|r| r.next[4] = 13),
        ),
        (
            "field `rewards[7]`: agent 7's reward",
            Box::new(|r| r.rewards[7] = 5.0),
        ),
        (
            "field `rewards[2]`: agent 2's reward NaN",
            Box::new(|r| r.rewards[2] = f64::NAN),
        ),
        (
            "field `used` is 11, but 10 uniforms were offered",
            Box::new(|r| r.used = 11),
        ),
    ];
    for (want, edit) in cases {
        let mut r = good.clone();
        edit(&mut r);
        let e = check_reply(m, &q, &r).expect_err("refused");
        println!("{e}");
        assert!(e.contains("iteration 3 step 2") && e.contains(want), "{e}");
    }
    // The core keeps the question open after a bad answer, and says what it waits for.
    let mut env = EnvCore::new(Arc::new(setup));
    let mut out = Vec::new();
    env.handle(EnvInput::Start(1), &mut out).unwrap();
    let Some(EnvOutput::Ask(q)) = out.pop() else {
        panic!("a served env asks for s_0")
    };
    assert!(q.is_reset() && q.uniforms.len() == 10);
    let mut bad = reference_answer(builtin.env.as_ref(), &q);
    bad.next.pop();
    assert!(env.handle(EnvInput::Answer(bad), &mut out).is_err());
    assert_eq!(
        env.waiting_for(),
        "the model's answer to the reset of iteration 1"
    );
}

/// Episodes at the uniform policy (theta = 0) driven through the env core: the mean of the
/// returns G_t (`EnvCore::last_return`, the `J_mc` of metrics.csv) must match the exact
/// J(0) within 4 standard errors, and the errors must be honest (a z-score, not a tolerance).
#[test]
fn the_monte_carlo_j_of_the_episodes_is_unbiased() {
    for name in ["paper-path-planning", "sensor-scheduling"] {
        let setup = Arc::new(spec(name).build().unwrap());
        let (n, na) = (setup.n(), setup.env.n_actions());
        let exact = Exact::new(setup.problem()).objective(&Params::zeros(n, setup.dim()));
        let mut window = common::run::metrics::ReturnWindow::default();
        let mut env = EnvCore::new(setup.clone());
        let episodes = 20_000u64;
        let mut out = Vec::new();
        for t in 1..=episodes {
            let mut draws = rng::stream(99, Who::Agent(0), t);
            env.handle(EnvInput::Start(t), &mut out).unwrap();
            while let Some(step) = out.iter().find_map(|o| match o {
                EnvOutput::Observe { obs, .. } if !obs.done => Some(obs.step),
                _ => None,
            }) {
                out.clear();
                for i in 0..n {
                    let action = Action {
                        iteration: t,
                        step,
                        action: draws.random_range(0..na),
                    };
                    env.handle(EnvInput::Action { from: i, action }, &mut out)
                        .unwrap();
                }
            }
            out.clear();
            window.push(t, env.last_return().expect("an episode"));
        }
        let (mean, se) = window.take(0, episodes);
        let z = (mean - exact) / se;
        println!("{name}: J(0) = {exact:.5}, J_mc = {mean:.5} +- {se:.5} over {episodes} episodes (z = {z:.2})");
        assert!(
            z.abs() < 4.0,
            "{name}: J_mc {mean} +- {se} vs exact {exact}"
        );
        assert!(
            se < 0.05 * exact.abs().max(0.1),
            "{name}: the error {se} is too wide to test"
        );
    }
}

// ---- Deployed, with the Python model server -------------------------------------------------

/// A served model under membership changes: the model is told each iteration's epoch in the
/// query (`ModelQuery::epoch`) and answers from it alone, building the environment of that
/// epoch's graph; the run is bit-identical to the built-in one under the same schedule.
#[test]
fn a_served_model_follows_membership_changes_told_in_each_query() {
    let mut base = spec("paper-path-planning");
    base.iterations = 200;
    base.membership = dscp_tests::paper_churn([40, 80, 120, 160]);
    let builtin = Arc::new(base.build().unwrap());
    let told = Arc::new(std::sync::Mutex::new(std::collections::BTreeSet::new()));
    let model = {
        let (builtin, told) = (builtin.clone(), told.clone());
        move |q: &ModelQuery| {
            let e = q
                .epoch
                .as_ref()
                .expect("a run with changes tells every query its epoch");
            told.lock().unwrap().insert(e.first);
            let u = q.universe.expect("told with the epoch");
            let epoch = builtin.for_epoch(e, u).expect("the epoch told");
            reference_answer(epoch.env.as_ref(), q)
        }
    };
    let setup = Arc::new(served(&base).build_with(no_custom_env).unwrap());
    let m = base.membership().unwrap();
    let mut sim = InProcess::with_membership(&setup, &m).unwrap();
    sim.set_model(Arc::new(move |q: &ModelQuery| Ok(model(q))));
    sim.run_to(200).unwrap();
    let mut local = InProcess::with_membership(&builtin, &m).unwrap();
    local.run_to(200).unwrap();
    assert_eq!(
        param_bits(&sim.thetas()),
        param_bits(&local.thetas()),
        "the served run under changes differs from the built-in one"
    );
    let told: Vec<u64> = told.lock().unwrap().iter().copied().collect();
    assert_eq!(
        told,
        vec![1, 40, 80, 120, 160],
        "the epochs told to the model"
    );
    println!("served under 4 membership changes: bit-identical to the built-in run");
}

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A python3 that imports zenoh and what tools/pettingzoo_model.py needs: the system's if it
/// does, else a virtual environment in target/python with eclipse-zenoh 1.10.2 (the release of
/// the Rust crates), NumPy, PettingZoo 1.24.3 (with its MPE environments: pygame) and
/// Gymnasium, made once, so that `cargo test`
/// does its own set-up on a fresh machine.
pub fn python() -> PathBuf {
    static PY: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    PY.get_or_init(|| {
        let imports = |py: &Path| {
            Command::new(py)
                .args([
                    "-c",
                    "import zenoh, numpy, pettingzoo, gymnasium, pygame, sumo, libsumo, sumolib",
                ])
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
        };
        let system = PathBuf::from("python3");
        if imports(&system) {
            return system;
        }
        let venv = repo().join("target/python");
        let py = venv.join("bin/python3");
        if !imports(&py) {
            let run = |cmd: &mut Command| {
                let st = cmd.status().expect("python3 runs");
                assert!(
                    st.success(),
                    "setting up {} failed: {cmd:?}",
                    venv.display()
                );
            };
            run(Command::new("python3").args(["-m", "venv"]).arg(&venv));
            run(Command::new(&py).args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "eclipse-zenoh==1.10.2",
                "numpy",
                "pettingzoo[mpe]==1.24.3",
                "gymnasium",
                "eclipse-sumo==1.28.0",
                "libsumo==1.28.0",
                "sumolib==1.28.0",
            ]));
        }
        assert!(
            imports(&py),
            "{} cannot import zenoh, numpy, pettingzoo, gymnasium, pygame and SUMO (sumo, libsumo, sumolib)",
            py.display()
        );
        py
    })
    .clone()
}

/// `python3 tools/<script> ARGS` from the repository: (success, stdout and stderr).
pub fn tool(script: &str, args: &[&str]) -> (bool, String) {
    let out = Command::new(python())
        .arg(repo().join("tools").join(script))
        .args(args)
        .current_dir(repo())
        .output()
        .expect("python3 runs");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// tools/serve_model.py serving the tables file `tables` (`tail`: more of its `tabular`
/// arguments, e.g. `--vectors`), connecting to `port`.
pub fn python_model(
    dir: &Path,
    tables: &Path,
    run: &str,
    port: u16,
    misbehave: Option<&str>,
    tail: &[&str],
) -> Proc {
    let mut command = vec!["tabular".to_string(), tables.display().to_string()];
    command.extend(tail.iter().map(|a| a.to_string()));
    model_process(dir, "serve_model.py", run, port, misbehave, &command)
}

/// A model of tools/ (`script`, its subcommand and arguments in `command`) connecting to
/// `port` for run `run`; its output in `dir`/model.log.
pub fn model_process(
    dir: &Path,
    script: &str,
    run: &str,
    port: u16,
    misbehave: Option<&str>,
    command: &[String],
) -> Proc {
    let mut args = vec![
        repo().join("tools").join(script).display().to_string(),
        "--connect".into(),
        format!("tcp/127.0.0.1:{port}"),
        "--run".into(),
        run.into(),
    ];
    if let Some(m) = misbehave {
        args.extend(["--misbehave".into(), m.into()]);
    }
    args.extend(command.iter().cloned());
    let log = dir.join("model.log");
    let file = std::fs::File::create(&log).unwrap();
    let child = Command::new(python())
        .args(&args)
        .stdout(file.try_clone().unwrap())
        .stderr(file)
        .stdin(Stdio::null())
        .spawn()
        .expect("python3 runs");
    Proc {
        name: "model".into(),
        child,
        log,
    }
}

/// The paper scenario written as tables (the Python model's data) and its served twin.
fn paper_files(dir: &Path) -> (PathBuf, PathBuf) {
    let paper = spec("paper-path-planning");
    let tab = dscp_tests::as_tables("paper-path-planning");
    let tables = dir.join("paper-tables.json");
    std::fs::write(&tables, tab.to_json_pretty()).unwrap();
    let scenario = dir.join("paper-served.json");
    std::fs::write(&scenario, served(&paper).to_json_pretty()).unwrap();
    (tables, scenario)
}

/// The Python model under a schedule (agent 4 leaves, an edge is added, 4 comes back): told
/// the epoch in every query, it answers from its edges; the deployed run is bit-identical to
/// the built-in model's in process under the same schedule. The model drops its 100th step
/// question unanswered (as one SIGKILLed while it answers would, before the env-server hears
/// that it left): the episode is asked again from its reset.
#[test]
fn the_python_model_follows_membership_changes_bit_identically() {
    use common::protocol::membership::{Change, EdgeChange, Join};
    let _one = serial();
    let dir = temp_dir("served-churn");
    let (tables, _) = paper_files(&dir);
    let mut paper = spec("paper-path-planning");
    paper.iterations = 60;
    paper.membership = vec![
        Change {
            at: 20,
            leave: vec![4],
            ..Change::default()
        },
        Change {
            at: 35,
            edges: Some(EdgeChange {
                add: vec![(0, 7)],
                remove: vec![],
            }),
            ..Change::default()
        },
        Change {
            at: 50,
            join: vec![Join {
                id: 4,
                edges: vec![(4, 9)],
                theta: None,
            }],
            ..Change::default()
        },
    ];
    let scenario = dir.join("paper-served-churn.json");
    std::fs::write(&scenario, served(&paper).to_json_pretty()).unwrap();
    let common = common_args(&scenario, "served-churn", &[]);
    let port = free_port();
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "0"])];
    let model = python_model(&dir, &tables, "served-churn", port, Some("drop:100"), &[]);
    for i in 0..10 {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(120));
    assert!(model.log_text().contains("dropping step question 100"));
    assert_asked_again(&procs[0].log_text());
    let setup = Arc::new(paper.build().unwrap());
    let mut local = InProcess::with_membership(&setup, &paper.membership().unwrap()).unwrap();
    local.run_to(60).unwrap();
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        param_bits(&local.thetas()),
        "the Python-served run under changes differs from the built-in model's"
    );
    println!("the Python model across 3 membership changes: bit-identical to the built-in one");
}

/// The env-server's log after a question ended unanswered: the model serving then was greeted
/// and asked the episode again (nemesis seed 92 trial 0: the run stopped there, the query had
/// ended before the matching listener heard that the model was SIGKILLed).
fn assert_asked_again(log: &str) {
    assert!(
        log.contains("greeting the one serving now") && log.contains("1 episodes asked again"),
        "the env-server did not ask the dropped question again: {log}"
    );
}

/// Bit-identical to the built-in model, with the 7th reset question dropped unanswered (asked
/// again of the same model after its hello).
#[test]
fn the_paper_scenario_served_from_python_is_bit_identical_to_the_built_in_model() {
    let _one = serial();
    let dir = temp_dir("served");
    let (tables, scenario) = paper_files(&dir);
    let iterations = 60u64;
    let it = iterations.to_string();
    let common = common_args(&scenario, "served", &["--iterations", &it]);
    let port = free_port();
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "20"])];
    let model = python_model(&dir, &tables, "served", port, Some("drop-reset:7"), &[]);
    for i in 0..10 {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(120));
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        builtin_bits(&spec("paper-path-planning"), iterations),
        "the Python-served run differs from the built-in model's"
    );
    assert!(model.log_text().contains("dropping reset question 7"));
    let log = procs[0].log_text();
    assert_asked_again(&log);
    let cost = log
        .lines()
        .find(|l| l.contains("served model:"))
        .expect("cost line");
    println!("{cost}");
    // Exact J does not exist for a served model: J is NaN, the Monte Carlo J is there.
    let csv = std::fs::read_to_string(dir.join("results/metrics.csv")).unwrap();
    let last: Vec<&str> = csv.lines().last().unwrap().split(',').collect();
    assert_eq!(last[0], "60");
    assert_eq!(last[1], "NaN");
    let j_mc: f64 = last[6].parse().unwrap();
    let se: f64 = last[7].parse().unwrap();
    assert!(
        j_mc.is_finite() && se > 0.0 && j_mc < 0.0,
        "J_mc {j_mc} +- {se}"
    );
}

/// A model SIGKILLed while the env-server waits for an agent (agent 0 stopped) and another
/// started, with the env-server's matching listener deaf (the test fault
/// DSCP_FAULT_DEAF_MODEL_LISTENER: under the nemesis's partitions, seed 92 trial 0, no
/// departure was heard and the new model was asked a step without its hello): the new model
/// answers `not greeted`, is greeted and asked the episode again; the run is bit-identical.
#[test]
fn a_model_restarted_unheard_answers_not_greeted_and_is_greeted_again() {
    let _one = serial();
    let run = "served-unheard";
    let dir = temp_dir(run);
    let (tables, scenario) = paper_files(&dir);
    let iterations = 60u64;
    let common = common_args(&scenario, run, &["--iterations", "60"]);
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let deaf = [("DSCP_FAULT_DEAF_MODEL_LISTENER", "1")];
    let env = dscp_tests::deploy::env_server_with_env(&dir, &common, &endpoint, &[], &deaf);
    let mut procs = vec![env];
    let mut first = python_model(&dir, &tables, run, port, None, &[]);
    for i in 0..10 {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    assert!(
        procs[0].wait_log("env-server: iteration", Duration::from_secs(60)),
        "no progress: {}",
        procs[0].log_text()
    );
    let signal = |sig: &str, p: &Proc| {
        let pid = p.child.id().to_string();
        assert!(Command::new("kill")
            .args([sig, &pid])
            .status()
            .unwrap()
            .success());
    };
    // The env-server waits for agent 0's action: no question is in flight once it has stopped.
    signal("-STOP", &procs[1]);
    std::thread::sleep(Duration::from_millis(500));
    first.child.kill().unwrap();
    let _ = first.child.wait();
    let second_dir = dir.join("second");
    std::fs::create_dir_all(&second_dir).unwrap();
    let second = python_model(&second_dir, &tables, run, port, None, &[]);
    assert!(
        second.wait_log("serving", Duration::from_secs(60)),
        "{}",
        second.log_text()
    );
    std::thread::sleep(Duration::from_millis(500));
    signal("-CONT", &procs[1]);
    expect_success(&mut procs, Duration::from_secs(120));
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        builtin_bits(&spec("paper-path-planning"), iterations),
        "the run with a model restarted unheard differs from the built-in model's"
    );
    assert!(
        second.log_text().contains("not greeted"),
        "{}",
        second.log_text()
    );
    assert!(procs[0].log_text().contains("greeting the one serving now"));
}

/// The env-server with a model that misbehaves (or none): it must fail with `want` in its log
/// within `limit`, and every process must exit.
fn failing_run(tag: &str, misbehave: Option<&str>, model: bool, want: &str, limit: Duration) {
    let _one = serial();
    let dir = temp_dir(tag);
    let (tables, scenario) = paper_files(&dir);
    let common = common_args(&scenario, tag, &["--iterations", "30"]);
    let port = free_port();
    let started = Instant::now();
    // The hello waits --join-timeout: 4 s when no model comes, 15 s for a Python model
    // starting beside 10 agents on 2 cores (it once took longer than 4 s to answer).
    let join = if model { "15" } else { "4" };
    let mut env = env_server(
        &dir,
        &common,
        port,
        &["--model-timeout", "2", "--join-timeout", join],
    );
    let _model = model.then(|| python_model(&dir, &tables, tag, port, misbehave, &[]));
    let mut agents: Vec<Proc> = (0..10)
        .map(|i| agent(&dir, &common, port, i, &[]))
        .collect();
    let status = env.wait_for(limit).unwrap_or_else(|| {
        panic!(
            "{tag}: the env-server still runs after {limit:?}:\n{}",
            tail(&env.log_text(), 2000)
        )
    });
    let took = started.elapsed();
    let log = env.log_text();
    println!(
        "{tag}: exit {status} after {took:.1?}: {}",
        tail(&log, 400).trim()
    );
    assert!(!status.success(), "{tag}: the env-server succeeded");
    assert!(
        log.contains(want),
        "{tag}: no `{want}` in:\n{}",
        tail(&log, 2000)
    );
    for a in agents.iter_mut() {
        assert!(
            a.wait_for(Duration::from_secs(20)).is_some(),
            "{tag}: {} did not exit after the abort",
            a.name
        );
    }
}

#[test]
fn a_model_that_answers_late_stops_the_run_within_its_timeout() {
    failing_run(
        "served-late",
        Some("late:5"),
        true,
        "did not answer iteration 1 step 0 within 2s (--model-timeout)",
        Duration::from_secs(30),
    );
}

#[test]
fn a_wrongly_shaped_answer_stops_the_run_naming_the_field() {
    failing_run(
        "served-short",
        Some("short"),
        true,
        "field `rewards` has 9 values, expected 10",
        Duration::from_secs(30),
    );
}

#[test]
fn a_model_error_stops_the_run_with_the_models_message() {
    failing_run(
        "served-error",
        Some("error"),
        true,
        "the model failed on purpose",
        Duration::from_secs(30),
    );
}

#[test]
fn no_model_stops_the_run_naming_the_key() {
    failing_run(
        "served-none",
        None,
        false,
        "no model serves dscp/served-none/model/info",
        Duration::from_secs(30),
    );
}
