//! The tabular environment kind (`"kind": "tabular"`): the paper scenario written as tables
//! (`dscp tabular`, `env::tabular::to_spec`) is the same MDP, so it has the same exact J and
//! gradient, and the same seed gives bit-identical runs, in process and deployed; and every
//! malformed table is refused with an error naming the field and the agent.

use common::learn::exact::Exact;
use common::model::env::tabular::to_spec;
use common::model::params::Params;
use common::protocol::scenario::ScenarioSpec;
use common::run::sim::InProcess;
use dscp_tests::deploy::{
    agent, common_args, env_server, expect_success, final_theta_bits, free_port, serial, temp_dir,
};
use dscp_tests::{param_bits, spec};
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::Duration;

fn paper_as_tables() -> ScenarioSpec {
    dscp_tests::as_tables("paper-path-planning")
}

fn run_bits(sp: &ScenarioSpec, iterations: u64) -> Vec<u64> {
    let mut sp = sp.clone();
    sp.iterations = iterations;
    let mut sim = InProcess::new(Arc::new(sp.build().unwrap()));
    for _ in 0..iterations {
        sim.run_iteration().unwrap();
    }
    param_bits(&sim.thetas())
}

#[test]
fn the_paper_scenario_as_tables_has_the_same_exact_j_and_gradient() {
    let paper = spec("paper-path-planning").build().unwrap();
    let tab = paper_as_tables().build().unwrap();
    assert_eq!(tab.env.name(), "tabular");
    // At theta = 0 and at a theta away from it (a few hundred learning steps).
    let mut sim = InProcess::new(Arc::new(spec("paper-path-planning").build().unwrap()));
    for _ in 0..300 {
        sim.run_iteration().unwrap();
    }
    for theta in [Params::zeros(paper.n(), paper.dim()), sim.thetas()] {
        let a = Exact::new(paper.problem()).evaluate(&theta, true);
        let b = Exact::new(tab.problem()).evaluate(&theta, true);
        assert_eq!(
            a.objective.to_bits(),
            b.objective.to_bits(),
            "J differs: {} vs {}",
            a.objective,
            b.objective
        );
        assert_eq!(
            param_bits(&a.gradient.unwrap()),
            param_bits(&b.gradient.unwrap()),
            "grad J differs"
        );
        println!("J = {} for both kinds", a.objective);
    }
}

#[test]
fn the_paper_scenario_as_tables_runs_bit_identically_in_process() {
    assert_eq!(
        run_bits(&paper_as_tables(), 400),
        run_bits(&spec("paper-path-planning"), 400),
        "the tabular kind's run differs from the path-planning kind's"
    );
}

/// The agents and the env-server take the tabular kind from the scenario file like any other.
#[test]
fn the_paper_scenario_as_tables_runs_bit_identically_deployed() {
    let _one = serial();
    let dir = temp_dir("tabular");
    let file = dir.join("paper-tabular.json");
    std::fs::write(&file, paper_as_tables().to_json_pretty()).unwrap();
    let iterations = 60u64;
    let it = iterations.to_string();
    let common = common_args(&file, "tabular", &["--iterations", &it]);
    let port = free_port();
    let mut procs = vec![env_server(&dir, &common, port, &[])];
    for i in 0..10 {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(120));
    assert_eq!(
        final_theta_bits(&dir.join("results")),
        run_bits(&spec("paper-path-planning"), iterations),
        "the deployed tabular run differs from the in-process path-planning run"
    );
}

/// The paper scenario's tables as JSON, changed by `edit`, then built: the error text.
fn error_of(edit: impl FnOnce(&mut Value)) -> String {
    let mut v: Value = serde_json::from_str(&paper_as_tables().to_json_pretty()).unwrap();
    edit(&mut v["environment"]);
    let text = serde_json::to_string(&v).unwrap();
    let dir = temp_dir("tabular-bad");
    let file = dir.join("bad.json");
    std::fs::write(&file, &text).unwrap();
    // The way every binary loads a scenario (net::args::CommonArgs::setup, dscp run).
    let spec = match common::run::cli::load_spec(&file, &Default::default()) {
        Ok(spec) => spec,
        Err(e) => {
            println!("{e}");
            return e;
        }
    };
    match spec.build() {
        Ok(_) => panic!("a malformed table was accepted"),
        Err(e) => {
            let msg = format!("scenario {}: {e}", file.display());
            println!("{msg}");
            msg
        }
    }
}

fn row(ns: usize, entries: &[(usize, f64)]) -> Value {
    let mut r = vec![0.0; ns];
    for &(s, p) in entries {
        r[s] = p;
    }
    json!(r)
}

#[test]
fn malformed_tables_are_refused_naming_the_field_and_the_agent() {
    let ns = 13;
    // Probabilities that do not sum to 1, in one agent's own transition table.
    let e = error_of(|env| {
        // (The paper's agents have their own initial states, so `agents` is there already.)
        let mut mine = env["transition"].clone();
        mine[2][1] = row(ns, &[(5, 0.5), (6, 0.4)]);
        env["agents"][3]["transition"] = mine;
    });
    assert!(
        e.contains("environment.agents[3].transition[2][1]")
            && e.contains("agent 3")
            && e.contains("sum to 0.9"),
        "{e}"
    );
    // A negative probability in the shared initial distribution.
    let e = error_of(|env| env["agents"][4]["initial"] = row(ns, &[(0, 1.5), (1, -0.5)]));
    assert!(
        e.contains("environment.agents[4].initial[1]")
            && e.contains("agent 4")
            && e.contains("non-negative"),
        "{e}"
    );
    // Wrong shapes: a transition row over 12 states, a unary row with 2 actions.
    let e = error_of(|env| env["transition"][4][0] = json!(vec![0.0; 12]));
    assert!(
        e.contains("environment.transition[4][0]")
            && e.contains("the shared table")
            && e.contains("has 12 entries, n_states is 13"),
        "{e}"
    );
    let e = error_of(|env| env["unary"][7] = json!([0.0, 1.0]));
    assert!(
        e.contains("environment.unary[7]") && e.contains("needs 3 (one per action)"),
        "{e}"
    );
    let e = error_of(|env| env["pairwise"][0][0][0] = json!([0.0]));
    assert!(
        e.contains("environment.pairwise[0][0][0]") && e.contains("one per action of j"),
        "{e}"
    );
    // A pair that is not an edge of the graph (kappa_r = 1): agents 0 and 7 are not neighbours.
    let e = error_of(|env| {
        let v = env["pairwise"].clone();
        env["pairs"] = json!([{ "i": 0, "j": 7, "v": v }]);
    });
    assert!(
        e.contains("environment.pairs[0]")
            && e.contains("agent 7 is not within kappa_r = 1 hops of agent 0"),
        "{e}"
    );
    // An agent out of range, a pair given twice.
    let e = error_of(|env| {
        let v = env["pairwise"].clone();
        env["pairs"] = json!([{ "i": 0, "j": 10, "v": v }]);
    });
    assert!(
        e.contains("environment.pairs[0]") && e.contains("agents 0..=9"),
        "{e}"
    );
    let e = error_of(|env| {
        let v = env["pairwise"].clone();
        env["pairs"] = json!([{ "i": 0, "j": 1, "v": v.clone() }, { "i": 0, "j": 1, "v": v }]);
    });
    assert!(
        e.contains("environment.pairs[1]") && e.contains("given twice"),
        "{e}"
    );
    // Per-agent tables for 3 of 10 agents; a table nobody gives.
    let e = error_of(|env| env["agents"] = json!([{}, {}, {}]));
    assert!(
        e.contains("environment.agents") && e.contains("one per agent (10)"),
        "{e}"
    );
    let e = error_of(|env| {
        env.as_object_mut().unwrap().remove("transition");
    });
    assert!(
        e.contains("environment.agents[0].transition") && e.contains("missing"),
        "{e}"
    );
    // A reward that is not a number (NaN or infinity written as null); an unknown field.
    // (serde loses the path inside the tagged `environment`; the message has line and column.)
    let e = error_of(|env| env["unary"][0][0] = json!(null));
    assert!(
        e.contains("bad.json") && e.contains("environment") && e.contains("expected f64"),
        "{e}"
    );
    let e = error_of(|env| env["transitions"] = json!([]));
    assert!(e.contains("transitions"), "{e}");
}

#[test]
fn an_environment_without_pairwise_rewards_has_no_tabular_form() {
    let setup = spec("power-control").build().unwrap();
    let e = to_spec(setup.env.as_ref()).unwrap_err();
    assert!(
        e.contains("power_control") && e.contains("not a sum of unary and pairwise terms"),
        "{e}"
    );
}

/// The example of tools/tabular.py as shipped loads and learns (CI also regenerates it with
/// the helper and compares).
#[test]
fn the_shipped_tabular_example_loads_and_learns() {
    let sp = spec("sensor-scheduling");
    let setup = Arc::new(sp.build().unwrap());
    assert_eq!(setup.env.name(), "tabular");
    let j0 = Exact::new(setup.problem())
        .evaluate(&Params::zeros(setup.n(), setup.dim()), false)
        .objective;
    let mut sim = InProcess::new(setup.clone());
    for _ in 0..2000 {
        sim.run_iteration().unwrap();
    }
    let j = Exact::new(setup.problem())
        .evaluate(&sim.thetas(), false)
        .objective;
    println!("sensor-scheduling: J {j0} -> {j} after 2000 iterations");
    assert!(j > j0 + 0.1, "J did not improve: {j0} -> {j}");
}
