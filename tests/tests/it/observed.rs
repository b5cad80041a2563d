//! A served model that answers feature vectors (`"n_features": F`, docs/FEATURES.md "Vectors
//! from the model"): it holds its states and answers phi_i(s_{i,tau}) per agent and step; the
//! agents act on pi_i(. | phi) and relay the vectors of their snapshots. Checked against
//! mathematics, not against itself: a model that answers phi_j(s) = row s of a built-in
//! feature matrix must give the bits of the built-in run over that matrix (the same policy
//! class, the same draws), with the paper's estimator and with the every-step one and the
//! linear baseline, in process and under correlated crashes. Wrongly shaped answers, vectors
//! of the wrong length and state-keyed baselines are refused by name. Deployed, with the
//! Python model tools/serve_model.py `tabular --vectors` killed mid-episode and started
//! again, the run is bit-identical too.

use common::learn::estimator::GradientEstimator;
use common::learn::q_baseline::QBaseline;
use common::model::env::served::ServedEnvSpec;
use common::model::features::FeatureSpec;
use common::protocol::scenario::{no_custom_env, EnvSpec, ScenarioSpec, Setup};
use common::protocol::served::{check_reply, reference_answer, ModelQuery, ModelReply};
use common::run::sim::InProcess;
use dscp_tests::{param_bits, spec};
use std::sync::{Arc, Mutex};

/// `base` (with a feature map) served by a model that answers vectors of the same F.
pub fn observed(base: &ScenarioSpec) -> ScenarioSpec {
    let setup = base.build().unwrap();
    let mut sp = base.clone();
    sp.features = FeatureSpec::default();
    sp.environment = EnvSpec::Served(ServedEnvSpec {
        valid_actions: None,
        n_states: None,
        n_features: Some(setup.policy.features().n_features()),
        n_actions: setup.env.n_actions(),
        reward_bound: setup.env.reward_bound(),
        uniforms: None,
        params: serde_json::Value::Null,
    });
    sp
}

/// The model of `builtin` with its states held here, answering phi_i(s_i) from the built-in
/// map instead of s_i: what a simulator over non-enumerable states does (traffic).
pub fn vector_answer(builtin: Arc<Setup>) -> impl Fn(&ModelQuery) -> ModelReply {
    let states = Mutex::new(Vec::<usize>::new());
    move |q: &ModelQuery| {
        let mut held = states.lock().unwrap();
        assert!(
            q.is_reset() || q.states.is_empty(),
            "the model holds its states"
        );
        let mut asked = q.clone();
        if !q.is_reset() {
            asked.states = held.clone();
        }
        let mut r = reference_answer(builtin.env.as_ref(), &asked);
        let map = builtin.policy.features();
        r.features = (r.next.iter().enumerate())
            .map(|(j, &s)| map.row(j, s).expect("a matrix map").to_vec())
            .collect();
        *held = std::mem::take(&mut r.next);
        r
    }
}

fn observed_sim(base: &ScenarioSpec) -> InProcess {
    let builtin = Arc::new(base.build().unwrap());
    let setup = Arc::new(observed(base).build_with(no_custom_env).unwrap());
    let mut sim = InProcess::new(setup);
    let model = vector_answer(builtin);
    sim.set_model(Arc::new(move |q: &ModelQuery| Ok(model(q))));
    sim
}

fn builtin_bits(base: &ScenarioSpec, iterations: u64) -> Vec<u64> {
    let mut sim = InProcess::new(Arc::new(base.build().unwrap()));
    sim.run_to(iterations).unwrap();
    param_bits(&sim.thetas())
}

fn with_features(name: &str, map: &str) -> ScenarioSpec {
    let mut sp = spec(name);
    sp.features = FeatureSpec::named(map);
    sp
}

#[test]
fn vectors_from_the_model_are_bit_identical_to_the_built_in_feature_map() {
    let mut every_step = with_features("paper-path-planning", "distance");
    every_step.gradient_estimator = GradientEstimator::EveryStep;
    every_step.q_baseline = QBaseline::LinearValues { rate: 0.05 };
    every_step.kappa_p = 2;
    let cases = [
        (
            "paper-path-planning+distance",
            with_features("paper-path-planning", "distance"),
        ),
        (
            "power-control+linear",
            with_features("power-control", "linear"),
        ),
        (
            "paper-path-planning+distance, every step, linear baseline, kappa_p 2",
            every_step,
        ),
    ];
    for (name, base) in cases {
        let iterations = 150;
        let mut sim = observed_sim(&base);
        sim.run_to(iterations).unwrap();
        let want = builtin_bits(&base, iterations);
        assert!(
            want.iter().any(|&b| b != 0),
            "{name}: the policy learnt nothing"
        );
        assert_eq!(
            param_bits(&sim.thetas()),
            want,
            "{name}: the run on the model's vectors differs from the built-in map's"
        );
        println!("{name}: vectors and built-in map bit-identical after {iterations} iterations");
    }
}

#[test]
fn a_vector_model_survives_correlated_crashes_bit_identically() {
    // The env restores the episode's vectors from its checkpoint (`answered.features`); the
    // agents' relays carry them again on resend.
    let base = with_features("paper-path-planning", "distance");
    let n = base.build().unwrap().n();
    let reference = builtin_bits(&base, 12);
    crate::served::crash_cases(&|| observed_sim(&base), &reference, 12, n, 8, 5);
}

#[test]
#[allow(clippy::type_complexity)]
fn wrongly_shaped_vectors_are_refused_naming_the_field_and_the_agent() {
    let base = with_features("paper-path-planning", "distance");
    let builtin = Arc::new(base.build().unwrap());
    let setup = observed(&base).build_with(no_custom_env).unwrap();
    let m = setup.env.served().unwrap();
    let model = vector_answer(builtin.clone());
    let reset = ModelQuery {
        iteration: 3,
        step: 0,
        states: vec![],
        actions: vec![],
        uniforms: vec![0.5; 10],
        epoch: None,
        universe: None,
    };
    check_reply(m, &reset, &model(&reset)).unwrap();
    let q = ModelQuery {
        step: 2,
        actions: vec![1; 10],
        ..reset
    };
    let good = model(&q);
    check_reply(m, &q, &good).unwrap();
    let cases: Vec<(&str, Box<dyn Fn(&mut ModelReply)>)> = vec![
        (
            "field `features` has 9 vectors, expected 10",
            Box::new(|r| {
                r.features.pop();
            }),
        ),
        (
            "field `features[4]`: agent 4's vector has 2 values, expected F = 3",
            Box::new(|r| {
                r.features[4].pop();
            }),
        ),
        (
            "field `features[6]`: agent 6's vector holds NaN",
            Box::new(|r| r.features[6][1] = f64::NAN),
        ),
        (
            "field `next`, but the scenario's model answers feature vectors",
            Box::new(|r| r.next = vec![0; 10]),
        ),
        (
            "field `rewards[7]`: agent 7's reward",
            Box::new(|r| r.rewards[7] = 50.0),
        ),
    ];
    for (want, edit) in cases {
        let mut r = good.clone();
        edit(&mut r);
        let e = check_reply(m, &q, &r).expect_err("refused");
        println!("{e}");
        assert!(e.contains("iteration 3 step 2") && e.contains(want), "{e}");
    }
    // And the other way round: vectors from a model declared over states.
    let served = crate::served::served(&spec("paper-path-planning"));
    let setup = served.build_with(no_custom_env).unwrap();
    let mut q = q.clone();
    q.states = vec![0; 10];
    let mut r = reference_answer(builtin.env.as_ref(), &q);
    r.features = vec![vec![0.0; 3]; 10];
    let e = check_reply(setup.env.served().unwrap(), &q, &r).expect_err("refused");
    assert!(
        e.contains("field `features`, but the scenario's model answers states"),
        "{e}"
    );
}

#[test]
fn a_vector_model_refuses_what_needs_a_state_index() {
    let base = with_features("paper-path-planning", "distance");
    let mut sp = observed(&base);
    sp.features = FeatureSpec::named("distance");
    let e = sp
        .build_with(no_custom_env)
        .err()
        .expect("refused")
        .to_string();
    println!("{e}");
    assert!(
        e.contains("features") && e.contains("leave `features` out"),
        "{e}"
    );
    for (kind, baseline) in [
        ("state_values", QBaseline::StateValues { rate: 0.1 }),
        ("action_values", QBaseline::ActionValues { rate: 0.1 }),
        ("reward_profiles", QBaseline::RewardProfiles { rate: 0.1 }),
    ] {
        let mut sp = observed(&base);
        sp.q_baseline = baseline;
        let e = sp
            .build_with(no_custom_env)
            .err()
            .expect("refused")
            .to_string();
        println!("{e}");
        assert!(e.contains("q_baseline") && e.contains(kind), "{e}");
    }
    let mut sp = observed(&base);
    let EnvSpec::Served(m) = &mut sp.environment else {
        unreachable!()
    };
    m.n_states = Some(13);
    let e = sp
        .build_with(no_custom_env)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("not both"), "{e}");
}

#[test]
fn an_agent_drops_observations_whose_vector_does_not_fit() {
    use common::protocol::agent::{AgentCore, AgentInput, AgentOutput, DropKind};
    use common::protocol::wire::Observation;
    let base = with_features("paper-path-planning", "distance");
    let setup = Arc::new(observed(&base).build_with(no_custom_env).unwrap());
    let mut core = AgentCore::new(setup, 3);
    let mut out = Vec::new();
    core.handle(AgentInput::Start(1), &mut out).unwrap();
    let obs = |features: &[f64]| Observation {
        iteration: 1,
        step: 0,
        state: 0,
        reward: None,
        t1: 0,
        t2: 0,
        done: false,
        features: Arc::from(features),
    };
    for (features, want) in [
        (&[][..], "a feature vector of 0 values, expected F = 3"),
        (
            &[1.0, 0.5][..],
            "a feature vector of 2 values, expected F = 3",
        ),
        (&[1.0, f64::INFINITY, 0.0][..], "a non-finite feature value"),
    ] {
        out.clear();
        core.handle(AgentInput::Observation(obs(features)), &mut out)
            .unwrap();
        let dropped = out.iter().any(|o| {
            matches!(o, AgentOutput::Dropped { kind: DropKind::Invalid, reason } if reason.contains(want))
        });
        assert!(dropped, "{want}: {out:?}");
    }
    // A state-answering scenario drops a vector.
    let setup = Arc::new(spec("paper-path-planning").build().unwrap());
    let mut core = AgentCore::new(setup, 3);
    core.handle(AgentInput::Start(1), &mut out).unwrap();
    out.clear();
    core.handle(AgentInput::Observation(obs(&[1.0, 0.0, 0.0])), &mut out)
        .unwrap();
    assert!(
        out.iter().any(|o| matches!(o, AgentOutput::Dropped { reason, .. } if reason.contains("a feature vector, but the model answers states"))),
        "{out:?}"
    );
}

/// The paper scenario as tables over the "distance" features written out as matrices: what
/// tools/serve_model.py `tabular --vectors` reads.
fn paper_tables_with_matrices() -> ScenarioSpec {
    let named = with_features("paper-path-planning", "distance")
        .build()
        .unwrap();
    let map = named.policy.features();
    let mut tab = dscp_tests::as_tables("paper-path-planning");
    tab.features = FeatureSpec::Matrices(
        (0..named.n())
            .map(|j| {
                (0..map.n_states())
                    .map(|s| map.row(j, s).unwrap().to_vec())
                    .collect()
            })
            .collect(),
    );
    tab
}

/// The tables with matrices (what the Python model reads) and the scenario of a model that
/// answers their rows, written into `dir`.
fn vector_files(dir: &std::path::Path) -> (ScenarioSpec, std::path::PathBuf, std::path::PathBuf) {
    let tab = paper_tables_with_matrices();
    let tables = dir.join("paper-matrices.json");
    std::fs::write(&tables, tab.to_json_pretty()).unwrap();
    let scenario = dir.join("paper-vectors.json");
    std::fs::write(&scenario, observed(&tab).to_json_pretty()).unwrap();
    (tab, tables, scenario)
}

/// tools/pettingzoo_model.py with `args`, its output and success.
fn pettingzoo_tool(args: &[&str]) -> (bool, String) {
    crate::served::tool("pettingzoo_model.py", args)
}

/// `env` (with `kwargs`) served by tools/pettingzoo_model.py to the agents of `scenario`
/// for 30 iterations under run name `run`: the final parameters' bits.
fn deploy_pettingzoo(
    dir: &std::path::Path,
    scenario: &std::path::Path,
    env: &str,
    kwargs: &str,
    run: &str,
) -> Vec<u64> {
    use dscp_tests::deploy::{
        agent, common_args, env_server, expect_success, final_theta_bits, free_port, Proc,
    };
    let out = dir.join(run);
    std::fs::create_dir_all(&out).unwrap();
    let common = common_args(scenario, run, &["--iterations", "30"]);
    let port = free_port();
    let mut procs = vec![env_server(&out, &common, port, &[])];
    let log = out.join("model.log");
    let file = std::fs::File::create(&log).unwrap();
    let repo = crate::served::repo();
    let child = std::process::Command::new(crate::served::python())
        .arg(repo.join("tools/pettingzoo_model.py"))
        .args(["--connect", &format!("tcp/127.0.0.1:{port}"), "--run", run])
        .args(["serve", env, "--kwargs", kwargs])
        .current_dir(&repo)
        .stdout(file.try_clone().unwrap())
        .stderr(file)
        .spawn()
        .expect("python3 runs");
    let _model = Proc {
        name: "model".into(),
        child,
        log,
    };
    let spec = common::protocol::scenario::ScenarioSpec::from_file(scenario).unwrap();
    let n = spec.build_with(no_custom_env).unwrap().n();
    for i in 0..n {
        procs.push(agent(&out, &common, port, i, &[]));
    }
    expect_success(&mut procs, std::time::Duration::from_secs(120));
    final_theta_bits(&out.join("results"))
}

/// PettingZoo environments deployed through tools/pettingzoo_model.py: MPE's simple_spread
/// (a well-kept package's; 3 agents, F = 18, 5 actions) and the example arterial
/// (examples/pettingzoo/queues.py). The runs complete and move theta, and a run is a
/// deterministic function of the seed (two runs, the same bits: what a restart from a
/// checkpoint relies on).
#[test]
fn pettingzoo_environments_are_served_as_vectors_deterministically() {
    let _one = dscp_tests::deploy::serial();
    let dir = dscp_tests::deploy::temp_dir("pettingzoo");
    let cases = [
        (
            "pettingzoo.mpe.simple_spread_v3:parallel_env",
            r#"{"continuous_actions": false, "max_cycles": 100}"#,
            "ring",
            "100",
            "3 agents on a ring, F = 18, |A| = 5",
            2,
        ),
        (
            "examples/pettingzoo/queues.py:parallel_env",
            "{}",
            "line",
            "1.1",
            "4 agents on a line, F = 3, |A| = 2",
            1,
        ),
    ];
    for (k, (env, kwargs, graph, bound, shape, runs)) in cases.into_iter().enumerate() {
        let scenario = dir.join(format!("case-{k}.json"));
        let (ok, text) = pettingzoo_tool(&[
            "scenario",
            env,
            "--kwargs",
            kwargs,
            "--graph",
            graph,
            "--reward-bound",
            bound,
            "--out",
            scenario.to_str().unwrap(),
        ]);
        assert!(ok && text.contains(shape), "{env}: {text}");
        let bits: Vec<Vec<u64>> = (0..runs)
            .map(|r| {
                deploy_pettingzoo(&dir, &scenario, env, kwargs, &format!("pettingzoo-{k}-{r}"))
            })
            .collect();
        assert!(bits[0].iter().any(|&b| b != 0), "{env}: theta moved");
        assert!(
            bits.windows(2).all(|w| w[0] == w[1]),
            "{env}: two runs of one seed differ"
        );
        println!("{env}: {runs} deployed runs of 30 iterations, the same bits");
    }
}

#[test]
fn a_pettingzoo_environment_dscp_cannot_read_is_refused_by_name() {
    let dir = dscp_tests::deploy::temp_dir("pettingzoo-bad");
    let file = dir.join("bad_spaces.py");
    // Agent b's observation space and everyone's action space as the kwargs say.
    std::fs::write(
        &file,
        "from gymnasium import spaces\n\
         from pettingzoo import ParallelEnv\n\
         class E(ParallelEnv):\n    \
             possible_agents = ['a', 'b']\n    \
             def __init__(self, obs_b, act):\n        \
                 self.b = {'discrete': spaces.Discrete(5), 'wide': spaces.Box(0, 1, (3,))}[obs_b]\n        \
                 self.act = {'discrete': spaces.Discrete(2), 'box': spaces.Box(-1, 1, (2,))}[act]\n    \
             def observation_space(self, agent):\n        \
                 return self.b if agent == 'b' else spaces.Box(0, 1, (2,))\n    \
             def action_space(self, agent):\n        \
                 return self.act\n\
         def make(**kw):\n    return E(**kw)\n",
    )
    .unwrap();
    let factory = format!("{}:make", file.display());
    let out = dir.join("s.json");
    for (kwargs, want) in [
        (
            r#"{"obs_b": "discrete", "act": "discrete"}"#,
            "agent 1 ('b'): observation space Discrete(5) is not a Box",
        ),
        (
            r#"{"obs_b": "wide", "act": "discrete"}"#,
            "observations flatten to [2, 3] numbers",
        ),
        (
            r#"{"obs_b": "wide", "act": "box"}"#,
            "agent 0 ('a'): action space Box(-1.0, 1.0, (2,), float32) is not a Discrete(n) from 0",
        ),
    ] {
        let args = [
            "scenario",
            &factory,
            "--kwargs",
            kwargs,
            "--reward-bound",
            "1",
            "--out",
            out.to_str().unwrap(),
        ];
        let (ok, text) = pettingzoo_tool(&args);
        println!("{text}");
        assert!(!ok && text.contains(want), "{kwargs}: {text}");
    }
    let (ok, text) = pettingzoo_tool(&[
        "scenario",
        "examples/pettingzoo/queues.py:nothing",
        "--reward-bound",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("has no function 'nothing'"), "{text}");
    let edges = dir.join("edges.json");
    std::fs::write(
        &edges,
        r#"[["signal_0", "signal_1"], ["signal_1", "signal_9"]]"#,
    )
    .unwrap();
    let (ok, text) = pettingzoo_tool(&[
        "scenario",
        "examples/pettingzoo/queues.py:parallel_env",
        "--graph",
        edges.to_str().unwrap(),
        "--reward-bound",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !ok && text.contains("edge 1: 'signal_9' is neither an agent id"),
        "{text}"
    );
}

/// A stateful model that dies in the middle of an episode and is started again: the
/// env-server asks the new one the episode's questions from its reset (each answer must be
/// the one recorded), and the run ends with the bits of the built-in run. (Its first 150
/// step questions are a plain deployment of the vector model: the vectors on the wire, in
/// the relays and in the update.)
#[test]
fn a_vector_model_restarted_mid_episode_and_at_a_reset_leaves_the_run_bit_identical() {
    use dscp_tests::deploy::{
        agent, common_args, env_server, expect_success, final_theta_bits, free_port, serial,
        temp_dir,
    };
    let _one = serial();
    let dir = temp_dir("observed-restart");
    let (tab, tables, scenario) = vector_files(&dir);
    let iterations = 40u64;
    let it = iterations.to_string();
    let common = common_args(&scenario, "observed-restart", &["--iterations", &it]);
    let port = free_port();
    let mut procs = vec![env_server(&dir, &common, port, &[])];
    let run = "observed-restart";
    let vectors = ["--vectors"];
    let mut first =
        crate::served::python_model(&dir, &tables, run, port, Some("crash:150"), &vectors);
    for i in 0..10 {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    let status = first.wait_for(std::time::Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| !s.success()),
        "the model did not crash: {status:?}"
    );
    let crashed = first.log_text();
    assert!(crashed.contains("crashing on purpose"), "{crashed}");
    let second_dir = dir.join("second");
    std::fs::create_dir_all(&second_dir).unwrap();
    // The second dies at its third reset question: the one after it must be greeted again
    // (the hello's graph is all a tabular model holds) before it is asked the reset.
    let mut second = crate::served::python_model(
        &second_dir,
        &tables,
        run,
        port,
        Some("crash-reset:3"),
        &vectors,
    );
    let status = second.wait_for(std::time::Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| !s.success()) && second.log_text().contains("at reset question 3"),
        "the second model did not crash at its reset: {status:?}"
    );
    let third_dir = dir.join("third");
    std::fs::create_dir_all(&third_dir).unwrap();
    let _third = crate::served::python_model(&third_dir, &tables, run, port, None, &vectors);
    expect_success(&mut procs, std::time::Duration::from_secs(120));
    let log = procs[0].log_text();
    assert!(
        log.contains("asking it the") && log.contains("2 episodes asked again"),
        "{log}"
    );
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        builtin_bits(&tab, iterations),
        "the run with a restarted model differs from the built-in one"
    );
}

/// An environment that ends before the DSCP episode does (its agents truncated after
/// `max_cycles` steps): from then on every agent answers reward 0 and its last observation
/// (an absorbing state), as tools/pettingzoo_model.py documents.
#[test]
fn agents_done_before_the_dscp_episode_ends_stay_absorbed() {
    let repo = crate::served::repo();
    let script = "import json, sys\n\
        sys.path.insert(0, 'tools')\n\
        import pettingzoo_model as pm\n\
        m = pm.ParallelModel(pm.load_factory('examples/pettingzoo/queues.py:parallel_env'), {'max_cycles': 2})\n\
        m.info({'n_agents': 4})\n\
        first = m.reset({'uniforms': [0.25]})\n\
        steps = [m.step({'actions': [1, 0, 1, 0], 'uniforms': []}) for _ in range(5)]\n\
        print(json.dumps({'reset': first, 'steps': steps}))\n";
    let out = std::process::Command::new(crate::served::python())
        .args(["-c", script])
        .current_dir(&repo)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        v["reset"]["used"], 1,
        "the reset spends one uniform (its seed)"
    );
    let steps = v["steps"].as_array().unwrap();
    let rewards =
        |k: usize| -> Vec<f64> { serde_json::from_value(steps[k]["rewards"].clone()).unwrap() };
    assert!(
        rewards(0).iter().any(|&r| r != 0.0) && rewards(1).iter().any(|&r| r != 0.0),
        "{v}"
    );
    for k in 2..5 {
        assert!(rewards(k).iter().all(|&r| r == 0.0), "step {k}: {v}");
        assert_eq!(
            steps[k]["features"], steps[1]["features"],
            "step {k}: the last observation"
        );
        assert_eq!(steps[k]["used"], 0);
    }
}
