//! A run that starts from a given theta (the scenario's `initial_theta`, beyond the paper's
//! theta = 0): every agent starts at its row and knows every other row, so the push-sum
//! estimates of the first iteration are exact; zeros given explicitly are the paper's run
//! bit for bit; bad rows are refused by field; a deployment starts from it bit-identically
//! to the in-process run, its first metrics row J(theta_1).

use common::protocol::scenario::ScenarioSpec;
use common::run::sim::InProcess;
use dscp_tests::deploy::{
    agent, common_args, dscp_run_bits, env_server, expect_success, final_theta_bits, free_port,
    metrics_rows, serial, temp_dir,
};
use dscp_tests::{spec, theta_bits};
use std::sync::Arc;
use std::time::Duration;

/// The paper scenario starting from rows spread over [-1, 1) (a golden-ratio sequence).
fn started(iterations: u64) -> ScenarioSpec {
    let mut sp = spec("paper-path-planning");
    sp.iterations = iterations;
    let d = sp.build().unwrap().dim();
    sp.initial_theta = Some(
        (0..10)
            .map(|i| {
                (0..d)
                    .map(|k| ((i * d + k) as f64 * 0.618_033_988_75).fract() * 2.0 - 1.0)
                    .collect()
            })
            .collect(),
    );
    sp
}

#[test]
fn a_run_starts_from_its_initial_theta_with_exact_estimates() {
    let sp = started(20);
    let setup = Arc::new(sp.build().unwrap());
    let mut sim = InProcess::new(setup.clone());
    let rows = sp.initial_theta.clone().unwrap();
    assert_eq!(
        sim.thetas(),
        common::model::params::Params::from_rows(&rows)
    );
    let theta_1 = sim.thetas();
    sim.run_iteration().unwrap();
    // Without the estimates started at the rows the agents would act on 0 for the others:
    // an error of about |theta_j| = 3.6 per pair.
    let e = sim.estimation_error(&theta_1);
    assert!(e.held < 1e-12 && e.used < 1e-12, "{e:?}");
    sim.run_to(20).unwrap();
    assert!(sim.thetas() != theta_1, "the run moved theta");

    // Zeros given explicitly: the paper's run, bit for bit.
    let mut zero = spec("paper-path-planning");
    zero.iterations = 50;
    let d = setup.dim();
    let mut given = zero.clone();
    given.initial_theta = Some(vec![vec![0.0; d]; 10]);
    let run = |sp: &ScenarioSpec| {
        let mut sim = InProcess::new(Arc::new(sp.build().unwrap()));
        sim.run_to(50).unwrap();
        theta_bits(&sim)
    };
    assert!(
        run(&zero) == run(&given),
        "explicit zeros differ from theta = 0"
    );

    // Bad rows, by field.
    let mut short = given.clone();
    short.initial_theta.as_mut().unwrap().pop();
    let e = short.build().err().unwrap().to_string();
    assert!(
        e.contains("initial_theta") && e.contains("9 rows for 10"),
        "{e}"
    );
    let mut wrong = given.clone();
    wrong.initial_theta.as_mut().unwrap()[3].push(1.0);
    let e = wrong.build().err().unwrap().to_string();
    assert!(
        e.contains("initial_theta[3]") && e.contains(&d.to_string()),
        "{e}"
    );
    let mut nan = given;
    nan.initial_theta.as_mut().unwrap()[2][0] = f64::NAN;
    let e = nan.build().err().unwrap().to_string();
    assert!(e.contains("initial_theta[2]"), "{e}");
}

#[test]
fn a_deployment_starts_from_the_initial_theta_bit_identically() {
    let _one = serial();
    let sp = started(60);
    let run = "initial-theta";
    let dir = temp_dir(run);
    let file = dir.join("scenario.json");
    std::fs::write(&file, sp.to_json_pretty()).unwrap();
    let local = dscp_run_bits(&file, &[], &dir);
    let port = free_port();
    let common = common_args(&file, run, &[]);
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "20"])];
    for i in 0..10 {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(180));
    let results = dir.join("results");
    assert!(
        final_theta_bits(&results) == local,
        "the deployed run differs from dscp run"
    );
    // Row 0 is J(theta_1), the same in both.
    let deployed = metrics_rows(&results);
    let in_process = metrics_rows(&dir.join("in-process"));
    assert_eq!(deployed[0], in_process[0]);
    let j0 = spec("paper-path-planning").build().unwrap();
    let j_zero = common::learn::exact::Exact::new(j0.problem())
        .objective(&common::model::params::Params::zeros(10, j0.dim()));
    assert!(
        deployed[0].1[1].parse::<f64>().unwrap() != j_zero,
        "row 0 is J(0), not J(theta_1)"
    );
}
