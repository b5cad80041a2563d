//! Every validation error of a scenario names its field (and the file, when read from one).

use common::protocol::scenario::ScenarioSpec;
use dscp_tests::scenario_path;
use serde_json::{json, Value};

fn paper() -> Value {
    serde_json::from_str(&std::fs::read_to_string(scenario_path("paper-path-planning")).unwrap())
        .unwrap()
}

fn power() -> Value {
    serde_json::from_str(&std::fs::read_to_string(scenario_path("power-control")).unwrap()).unwrap()
}

/// The error of a modified scenario; asserts it mentions every needle.
fn error_of(v: Value, needles: &[&str]) {
    let text = v.to_string();
    let err = match ScenarioSpec::from_json(&text) {
        Err(e) => e.to_string(),
        Ok(spec) => match spec.build() {
            Err(e) => e.to_string(),
            Ok(_) => panic!("accepted an invalid scenario: {text}"),
        },
    };
    for n in needles {
        assert!(err.contains(n), "error `{err}` does not mention `{n}`");
    }
}

fn with(mut v: Value, path: &[&str], value: Value) -> Value {
    let mut cur = &mut v;
    for p in &path[..path.len() - 1] {
        cur = match p.parse::<usize>() {
            Ok(k) => &mut cur[k],
            Err(_) => &mut cur[*p],
        };
    }
    cur[path[path.len() - 1]] = value;
    v
}

#[test]
fn shipped_scenarios_are_valid() {
    for name in [
        "paper-path-planning",
        "power-control",
        "tiny-line",
        "ring-100",
        "ring-1000",
    ] {
        ScenarioSpec::from_file(&scenario_path(name))
            .unwrap()
            .build()
            .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}

#[test]
fn unknown_fields_are_named() {
    error_of(with(paper(), &["colour"], json!(1)), &["colour"]);
    error_of(
        with(paper(), &["environment", "speed"], json!(1)),
        &["speed", "environment"],
    );
    error_of(
        with(paper(), &["step_size", "decay"], json!(1)),
        &["decay", "step_size"],
    );
    error_of(
        with(paper(), &["graph", "weights"], json!([])),
        &["weights", "graph"],
    );
}

#[test]
fn wrong_types_name_the_field() {
    error_of(with(paper(), &["kappa_p"], json!(-1)), &["kappa_p"]);
    error_of(with(paper(), &["gamma"], json!("high")), &["gamma"]);
    error_of(
        with(paper(), &["environment", "kind"], json!("maze")),
        &["environment", "maze"],
    );
}

#[test]
fn invalid_values_name_the_field() {
    error_of(with(paper(), &["gamma"], json!(1.0)), &["gamma", "(0, 1)"]);
    error_of(with(paper(), &["gamma"], json!(0.0)), &["gamma"]);
    error_of(with(paper(), &["kappa_r"], json!(0)), &["kappa_r"]);
    error_of(
        with(paper(), &["kappa_r"], json!(3)),
        &["kappa_r", "kappa_p"],
    );
    error_of(
        with(paper(), &["policy_self_weight"], json!(0.0)),
        &["policy_self_weight"],
    );
    error_of(
        with(paper(), &["policy_self_weight"], json!(1.5)),
        &["policy_self_weight"],
    );
    error_of(with(paper(), &["iterations"], json!(0)), &["iterations"]);
    error_of(
        with(
            paper(),
            &["step_size"],
            json!({"kind": "constant", "value": -0.1}),
        ),
        &["step_size.value"],
    );
    error_of(
        with(
            paper(),
            &["step_size"],
            json!({"kind": "harmonic", "a": 1.0, "b": -2.0}),
        ),
        &["step_size.b"],
    );
    error_of(
        with(paper(), &["environment", "r_eps"], json!(-0.5)),
        &["environment.r_eps"],
    );
    error_of(
        with(paper(), &["environment", "w_c"], json!(-1.0)),
        &["environment.w_c"],
    );
    error_of(
        with(paper(), &["environment", "destination"], json!("z")),
        &["environment.destination", "`z`"],
    );
    error_of(
        with(paper(), &["environment", "destination"], json!("b1")),
        &["environment.destination", "out-edges"],
    );
    error_of(
        with(paper(), &["environment", "starts"], json!([])),
        &["environment.starts"],
    );
    error_of(
        with(paper(), &["environment", "starts"], json!(["b1", "q"])),
        &["environment.starts[1]", "`q`"],
    );
    error_of(
        with(
            paper(),
            &["environment", "locations", "1", "out"],
            json!(["c1", "c2", "c3"]),
        ),
        &["environment.locations[1].out", "b2"],
    );
    error_of(
        with(
            paper(),
            &["environment", "locations", "1", "out"],
            json!(["x9"]),
        ),
        &["environment.locations[1].out[0]", "x9"],
    );
    error_of(
        with(
            paper(),
            &["environment", "locations", "2", "name"],
            json!("b1"),
        ),
        &["environment.locations[2].name", "twice"],
    );
    error_of(
        with(power(), &["environment", "sigma"], json!(0.0)),
        &["environment.sigma"],
    );
    error_of(
        with(power(), &["environment", "p_max"], json!(0)),
        &["environment.p_max"],
    );
    error_of(
        with(power(), &["environment", "cross_gain"], json!([0.3, 0.1])),
        &["environment.cross_gain"],
    );
    error_of(
        with(power(), &["environment", "initial_power"], json!(9)),
        &["environment.initial_power"],
    );
    error_of(
        with(power(), &["environment", "u"], json!(-1.0)),
        &["environment.u"],
    );
}

#[test]
fn graph_errors_name_the_graph_and_the_problem() {
    error_of(
        with(paper(), &["graph", "edges"], json!([[0, 1], [1, 10]])),
        &["graph", "agent 10"],
    );
    error_of(
        with(paper(), &["graph", "edges"], json!([[0, 1], [1, 0]])),
        &["graph", "more than once"],
    );
    error_of(
        with(paper(), &["graph", "edges"], json!([[0, 0]])),
        &["graph", "self-loop"],
    );
    error_of(
        with(paper(), &["graph", "edges"], json!([[0, 1]])),
        &["graph", "not connected"],
    );
    error_of(
        with(
            paper(),
            &["graph"],
            json!({"kind": "random_geometric", "n": 10, "radius": -0.2, "seed": 1}),
        ),
        &["graph.radius"],
    );
    error_of(
        with(paper(), &["graph"], json!({"kind": "ring", "n": 0})),
        &["graph"],
    );
}

#[test]
fn file_errors_name_the_file() {
    let dir = dscp_tests::deploy::temp_dir("validation");
    let path = dir.join("broken.json");
    std::fs::write(&path, "{ \"name\": \"x\", ").unwrap();
    let e = ScenarioSpec::from_file(&path).unwrap_err().to_string();
    assert!(e.contains("broken.json"), "{e}");
    let e = ScenarioSpec::from_file(&dir.join("missing.json"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("missing.json") && e.contains("cannot read"),
        "{e}"
    );
}

/// Feature maps (docs/FEATURES.md): an unknown name lists the maps there are; a matrix of the
/// wrong shape, ragged rows, the wrong number of per-agent matrices and a bad mask of valid
/// actions each name the field and what is wrong.
#[test]
fn bad_feature_maps_and_masks_name_the_field() {
    error_of(
        with(paper(), &["features"], json!("pixels")),
        &["features", "pixels", "one_hot", "distance"],
    );
    error_of(
        with(power(), &["features"], json!("distance")),
        &["features", "distance", "linear"],
    );
    error_of(
        with(paper(), &["features"], json!(3)),
        &["features", "one_hot"],
    );
    error_of(
        with(
            paper(),
            &["features"],
            json!({"matrix": [[1.0, 0.0]], "matrices": []}),
        ),
        &["features", "exactly one"],
    );
    error_of(
        with(
            paper(),
            &["features"],
            json!({"matrix": [[1.0, 0.0], [0.0, 1.0]]}),
        ),
        &["features.matrix", "2 rows", "13"],
    );
    let mut ragged = vec![json!([1.0, 0.0]); 13];
    ragged[4] = json!([1.0]);
    error_of(
        with(paper(), &["features"], json!({ "matrix": ragged })),
        &[
            "features.matrix",
            "state 4 has 1 features",
            "pad with zeros",
        ],
    );
    let one = vec![json!([1.0, 0.0]); 13];
    error_of(
        with(
            paper(),
            &["features"],
            json!({ "matrices": [one.clone(), one] }),
        ),
        &["features.matrices", "2 matrices", "10 agents"],
    );
    let mut tab = serde_json::to_value(dscp_tests::as_tables("tiny-line")).unwrap();
    let agents = &mut tab["environment"]["agents"];
    if agents.as_array().is_none_or(|a| a.is_empty()) {
        *agents = json!([{}, {}, {}]);
    }
    error_of(
        with(
            tab.clone(),
            &["environment", "agents", "1", "valid_actions"],
            json!([0, 7]),
        ),
        &["environment.agents[1].valid_actions", "action 7", "0..3"],
    );
    error_of(
        with(
            tab.clone(),
            &["environment", "agents", "1", "valid_actions"],
            json!([]),
        ),
        &["environment.agents[1].valid_actions", "at least one"],
    );
    error_of(
        with(
            tab,
            &["environment", "agents", "2", "valid_actions"],
            json!([1, 1]),
        ),
        &["environment.agents[2].valid_actions", "twice"],
    );
}
