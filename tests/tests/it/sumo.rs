//! Traffic signals in SUMO (tools/sumo_model.py, docs/TRAFFIC.md) on the tiny network that
//! `sumo_model.py tiny` generates (netgenerate, 2 x 2 signals; randomTrips.py): deployed runs
//! are a deterministic function of the seed, also when the model holding the simulation
//! dies mid-episode, and `dscp run` in one process has the same bits; the classical controllers drive the whole demand; bad networks are
//! refused by name.

use crate::served::tool;
use dscp_tests::deploy::{
    agent, common_args, dscp_run_bits, env_server, expect_success, final_theta_bits, free_port,
    serial, temp_dir, Proc,
};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The tiny network and its scenario in `dir`: (scenario path).
fn tiny(dir: &Path) -> PathBuf {
    tiny_with(dir, "lanes")
}

/// `tiny` with the feature set `features` (`scenario --features`).
fn tiny_with(dir: &Path, features: &str) -> PathBuf {
    tiny_scenario(
        dir,
        &format!("sumo-tiny-{features}.json"),
        &["--features", features],
    )
}

/// The tiny network's scenario `name` in `dir`, written with `scenario ... options`.
fn tiny_scenario(dir: &Path, name: &str, options: &[&str]) -> PathBuf {
    let net = dir.join("net");
    let (ok, text) = tool("sumo_model.py", &["tiny", "--out", net.to_str().unwrap()]);
    assert!(ok, "{text}");
    let scenario = dir.join(name);
    let cfg = net.join("tiny.sumocfg");
    let (c, s) = (cfg.to_str().unwrap(), scenario.to_str().unwrap());
    let args = [&["scenario", c][..], options, &["--out", s]].concat();
    let (ok, text) = tool("sumo_model.py", &args);
    assert!(ok && text.contains("4 signals, 4 edges"), "{text}");
    scenario
}

fn model(dir: &Path, scenario: &Path, run: &str, port: u16, misbehave: Option<&str>) -> Proc {
    let command = ["serve".to_string(), scenario.display().to_string()];
    crate::served::model_process(dir, "sumo_model.py", run, port, misbehave, &command)
}

/// A deployed run of `iterations` over the SUMO model; with `crash_at`, the first model
/// dies at that step question and a second one is started. The final parameters' bits and
/// the env-server's log.
fn deploy(dir: &Path, scenario: &Path, run: &str, crash_at: Option<u32>) -> (Vec<u64>, String) {
    let out = dir.join(run);
    std::fs::create_dir_all(&out).unwrap();
    let common = common_args(scenario, run, &["--iterations", "12"]);
    let port = free_port();
    let mut procs = vec![env_server(&out, &common, port, &[])];
    let crash = crash_at.map(|k| format!("crash:{k}"));
    let mut first = model(&out, scenario, run, port, crash.as_deref());
    for i in 0..4 {
        procs.push(agent(&out, &common, port, i, &[]));
    }
    let _second = crash_at.map(|_| {
        let status = first.wait_for(Duration::from_secs(90));
        assert!(
            status.is_some_and(|s| !s.success()),
            "the model did not crash: {status:?} {}",
            first.log_text()
        );
        let again = out.join("second");
        std::fs::create_dir_all(&again).unwrap();
        model(&again, scenario, run, port, None)
    });
    expect_success(&mut procs, Duration::from_secs(180));
    (final_theta_bits(&out.join("results")), procs[0].log_text())
}

/// Two deployments of one seed end with the same bits, one of them with its model (which
/// holds the simulation) dead at its 200th step question: the new model rebuilds the pool of
/// rho from the seed and is asked the episode again from its reset. `dscp run` in one
/// process, and one SIGKILLed and resumed, end with them too.
#[test]
fn a_sumo_network_deployed_is_a_function_of_its_seed_also_across_a_model_crash() {
    let one = serial();
    let dir = temp_dir("sumo-deploy");
    let scenario = tiny(&dir);
    let (a, log) = deploy(&dir, &scenario, "sumo-a", None);
    assert!(a.iter().any(|&b| b != 0), "theta moved: {log}");
    assert!(log.contains("0 inputs rejected"), "{log}");
    let (b, log) = deploy(&dir, &scenario, "sumo-crash", Some(200));
    assert!(log.contains("1 episodes asked again"), "{log}");
    assert_eq!(a, b, "the run whose model crashed differs");
    // The rest runs in this process and its model: other deployments may go on beside it.
    drop(one);
    // `dscp run` in one process, its model started by it over one Zenoh session.
    let model = format!(
        "exec {} {} serve {}",
        crate::served::python().display(),
        crate::served::repo().join("tools/sumo_model.py").display(),
        scenario.display()
    );
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    // With the policy judged on the whole demand at 0 and at the end (it cannot change the run).
    let judge = format!(
        "exec {} {} control {} --controller dscp --theta \"$DSCP_THETA\" --seeds 901 --json \"$DSCP_EVAL_OUT\"",
        crate::served::python().display(),
        crate::served::repo().join("tools/sumo_model.py").display(),
        scenario.display()
    );
    let d = dscp_run_bits(
        &scenario,
        &[
            "--iterations",
            "12",
            "--model",
            &model,
            "--model-listen",
            &listen,
            "--policy-eval",
            &judge,
        ],
        &dir,
    );
    assert_eq!(a, d, "dscp run differs from the deployed run");
    let csv = std::fs::read_to_string(dir.join("in-process/policy_eval.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert!(
        rows.len() == 3
            && rows[0]
                == "iteration,wall_time_s,delay,depart_delay,total_delay,trips,vehicles,waiting"
            && rows[1].starts_with("0,")
            && rows[2].starts_with("12,"),
        "{csv}"
    );
    assert!(dir.join("in-process/policy_eval_delay.svg").exists());
    // dscp run SIGKILLed after a checkpoint (its model stops with it: PR_SET_PDEATHSIG) and
    // resumed with a new model: the same bits.
    let killed = dir.join("killed");
    let args = |resume: bool| {
        let mut c = std::process::Command::new(dscp_tests::deploy::bin_dir().join("dscp"));
        c.arg("run")
            .arg(&scenario)
            .args(["--iterations", "12", "--eval-every", "3", "--model", &model])
            .args(["--model-listen", &listen, "--policy-eval", "none", "--out"])
            .arg(&killed)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        if resume {
            c.arg("--resume");
        }
        c
    };
    let mut first = args(false).spawn().unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while !killed.join("checkpoint.json").exists() && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    first.kill().unwrap();
    first.wait().unwrap();
    let serving = || {
        std::fs::read_dir("/proc").unwrap().flatten().any(|p| {
            std::fs::read(p.path().join("cmdline")).is_ok_and(|c| {
                let c = String::from_utf8_lossy(&c).replace('\0', " ");
                c.contains("sumo_model.py serve") && c.contains(scenario.to_str().unwrap())
            })
        })
    };
    let gone = std::time::Instant::now() + Duration::from_secs(10);
    while serving() && std::time::Instant::now() < gone {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(!serving(), "the model outlived the killed run");
    assert!(
        args(true).status().unwrap().success(),
        "the resumed run failed"
    );
    assert_eq!(a, final_theta_bits(&killed), "the resumed run differs");
}

fn delay(text: &str) -> f64 {
    let at = text.find("delay ").expect("a delay figure") + 6;
    text[at..].split(' ').next().unwrap().parse().unwrap()
}

/// The whole demand (30 minutes) under each controller, SUMO's tripinfo read back: every
/// controller completes trips, and max-pressure and greedy, which react to the queues, lose
/// less time than netgenerate's fixed programme (about 68 s against 29 s on this demand).
#[test]
fn controllers_drive_the_whole_demand_and_read_sumos_tripinfo() {
    let dir = temp_dir("sumo-control");
    let scenario = tiny(&dir);
    let s = scenario.to_str().unwrap();
    let run = |c: &str| {
        let (ok, text) = tool(
            "sumo_model.py",
            &["control", s, "--controller", c, "--seeds", "7"],
        );
        assert!(ok && text.contains("trips "), "{c}: {text}");
        println!("{}", text.trim());
        delay(&text)
    };
    let fixed = run("fixed");
    for c in ["max-pressure", "greedy"] {
        let d = run(c);
        assert!(d < fixed, "{c}: delay {d} s, fixed time {fixed} s");
    }
    // A DSCP policy: theta = 0 is the uniform policy over the green phases.
    let theta = dir.join("zero.json");
    let sc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&scenario).unwrap()).unwrap();
    let d = sc["environment"]["n_features"].as_u64().unwrap()
        * sc["environment"]["n_actions"].as_u64().unwrap();
    let zero = vec![vec![0.0; d as usize]; 4];
    std::fs::write(&theta, serde_json::json!({ "theta": zero }).to_string()).unwrap();
    let (ok, text) = tool(
        "sumo_model.py",
        &[
            "control",
            s,
            "--controller",
            "dscp",
            "--theta",
            theta.to_str().unwrap(),
            "--seeds",
            "7",
        ],
    );
    assert!(ok && text.contains("dscp seed 7"), "{text}");
}

/// The per-phase features hold the classical controllers: max-pressure and greedy written
/// as theta (`sumo_model.py linear`) and driven as a DSCP policy's most likely phase give
/// the controllers' own tripinfo to the last digit, over the whole demand (a check of the
/// features against the controllers' definitions, and of the policy's layout). Both the
/// per-phase columns (`phases`) and the action features with one theta shared by the phases
/// (`phase-actions`); the rules with ties to the current phase and to the first.
#[test]
fn max_pressure_and_greedy_are_linear_policies_over_the_phase_features() {
    let dir = temp_dir("sumo-linear");
    let figures = |text: &str| {
        text.split_once(": delay")
            .map(|(_, f)| f.trim().to_string())
    };
    for (features, c) in [
        ("phases", "max-pressure"),
        ("phases", "greedy"),
        ("phase-actions", "max-pressure"),
        ("phase-actions", "greedy"),
        // Ties to the first phase (RESCO's rule): theta without the weight on staying.
        ("phases", "max-pressure-first"),
        ("phase-actions", "greedy-first"),
    ] {
        let scenario = tiny_with(&dir, features);
        let s = scenario.to_str().unwrap();
        let (ok, own) = tool(
            "sumo_model.py",
            &["control", s, "--controller", c, "--seeds", "7"],
        );
        assert!(ok, "{own}");
        let theta = dir.join(format!("{features}-{c}.json"));
        let t = theta.to_str().unwrap();
        let (ok, text) = tool(
            "sumo_model.py",
            &["linear", s, "--controller", c, "--out", t],
        );
        assert!(ok, "{text}");
        let (ok, linear) = tool(
            "sumo_model.py",
            &[
                "control",
                s,
                "--controller",
                "dscp",
                "--theta",
                t,
                "--greedy-policy",
                "--seeds",
                "7",
            ],
        );
        assert!(ok, "{linear}");
        println!("{}\n{}", own.trim(), linear.trim());
        assert!(
            figures(&own).is_some() && figures(&own) == figures(&linear),
            "{features}, {c}: {own} | {linear}"
        );
    }
}

/// A network without traffic lights, a route file that is not XML, a missing file, and
/// SUMO not installed: each a message that names it.
#[test]
fn bad_networks_are_refused_by_name() {
    let dir = temp_dir("sumo-bad");
    let scenario = tiny(&dir);
    let net = dir.join("net/tiny.net.xml");
    let out = dir.join("out.json");
    let o = out.to_str().unwrap();
    let garbage = dir.join("broken.rou.xml");
    std::fs::write(&garbage, "<routes><vehicle id=").unwrap();
    let g = garbage.to_str().unwrap();
    let n = net.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["scenario", n, "--out", o],
            "needs its demand: --routes",
        ),
        (
            vec!["scenario", n, "--routes", g, "--out", o],
            "SUMO refused",
        ),
        (
            vec!["scenario", "/nonexistent.sumocfg", "--out", o],
            "/nonexistent.sumocfg: no such file",
        ),
        (
            vec!["control", "/nonexistent.json"],
            "/nonexistent.json: not a scenario of tools/sumo_model.py",
        ),
    ];
    for (args, expect) in cases {
        let (ok, text) = tool("sumo_model.py", &args);
        assert!(
            !ok && text.contains(expect),
            "{args:?}: expected {expect:?}, got {text}"
        );
    }
    // The same grid with priority junctions: no traffic lights.
    let plain = dir.join("plain.net.xml");
    let home = std::process::Command::new(crate::served::python())
        .args(["-c", "import sumo; print(sumo.SUMO_HOME)"])
        .output()
        .unwrap();
    let home = String::from_utf8(home.stdout).unwrap();
    let st = std::process::Command::new(Path::new(home.trim()).join("bin/netgenerate"))
        .args([
            "--grid",
            "--grid.number",
            "2",
            "--grid.length",
            "150",
            "--grid.attach-length",
            "150",
            "--no-turnarounds",
            "true",
            "--seed",
            "1",
            "--default-junction-type",
            "priority",
            "-o",
        ])
        .arg(&plain)
        .output()
        .unwrap();
    assert!(st.status.success());
    let rou = dir.join("net/tiny.rou.xml");
    let (ok, text) = tool(
        "sumo_model.py",
        &[
            "scenario",
            plain.to_str().unwrap(),
            "--routes",
            rou.to_str().unwrap(),
            "--out",
            o,
        ],
    );
    assert!(!ok && text.contains("no traffic lights"), "{text}");
    // Python without its site packages: no SUMO.
    let out = std::process::Command::new(crate::served::python())
        .arg("-S")
        .arg(crate::served::repo().join("tools/sumo_model.py"))
        .args(["control", scenario.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && text.contains("pip install eclipse-sumo==1.28.0"),
        "{text}"
    );
}

/// rho recorded under max-pressure (`scenario --pool-controller`, beyond the fixed-time
/// programme the issue names: docs/TRAFFIC.md), with the time-loss reward (`--reward`): a
/// function of the seed like the default problem, and another one (the run differs from the
/// default's); a pool controller or a reward that is not one is refused by its field.
#[test]
fn a_max_pressure_pool_and_the_time_loss_reward_are_functions_of_the_seed() {
    let dir = temp_dir("sumo-pool");
    let fixed = tiny_with(&dir, "phase-actions");
    let options = [
        "--features",
        "phase-actions",
        "--pool-controller",
        "max-pressure",
        "--reward",
        "time-loss",
    ];
    let mp = tiny_scenario(&dir, "sumo-tiny-mp-pool.json", &options);
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let run = |scenario: &Path, at: &str| {
        let model = format!(
            "exec {} {} serve {}",
            crate::served::python().display(),
            crate::served::repo().join("tools/sumo_model.py").display(),
            scenario.display()
        );
        let args = [
            "--iterations",
            "4",
            "--policy-eval",
            "none",
            "--model",
            &model,
            "--model-listen",
            &listen,
        ];
        dscp_run_bits(scenario, &args, &dir.join(at))
    };
    let a = run(&mp, "a");
    assert_eq!(
        a,
        run(&mp, "b"),
        "two runs over the max-pressure pool differ"
    );
    assert_ne!(
        a,
        run(&fixed, "f"),
        "the max-pressure pool is the fixed-time one"
    );
    for (field, value) in [("pool_controller", "sometimes"), ("reward", "happiness")] {
        let mut sc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&mp).unwrap()).unwrap();
        sc["environment"]["params"]["sumo"][field] = value.into();
        let bad = dir.join(format!("bad-{field}.json"));
        std::fs::write(&bad, sc.to_string()).unwrap();
        let (ok, text) = tool("sumo_model.py", &["control", bad.to_str().unwrap()]);
        let expect = format!("params.sumo.{field} is '{value}'");
        assert!(!ok && text.contains(&expect), "{field}: {text}");
    }
}
