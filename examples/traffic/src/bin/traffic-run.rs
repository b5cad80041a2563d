//! The traffic scenario in one process (`common::run::sim::InProcess`, the same cores as the
//! deployment): `traffic-run SCENARIO OUT_DIR` runs the scenario's iterations and writes
//! OUT_DIR/final_theta.json, and prints exact J before and after.
use common::learn::exact::Exact;
use common::model::params::Params;
use common::run::sim::InProcess;
use std::process::ExitCode;
use std::sync::Arc;

fn run(scenario: &str, out: &str) -> Result<(), String> {
    let spec = common::run::cli::load_spec(scenario.as_ref(), &Default::default())?;
    let setup = Arc::new(
        spec.build_with(dscp_example_traffic::factory)
            .map_err(|e| format!("scenario {scenario}: {e}"))?,
    );
    let j0 = Exact::new(setup.problem())
        .evaluate(&Params::zeros(setup.n(), setup.dim()), false)
        .objective;
    let mut sim = InProcess::new(setup.clone());
    for _ in 0..spec.iterations {
        sim.run_iteration()?;
    }
    let theta = sim.thetas();
    let j = Exact::new(setup.problem())
        .evaluate(&theta, false)
        .objective;
    let rows: Vec<Vec<f64>> = theta
        .as_slice()
        .chunks(setup.dim())
        .map(<[f64]>::to_vec)
        .collect();
    std::fs::create_dir_all(out).map_err(|e| format!("cannot create {out}: {e}"))?;
    let record = serde_json::json!({ "scenario_hash": setup.hash, "iterations": spec.iterations, "theta": rows });
    std::fs::write(
        format!("{out}/final_theta.json"),
        serde_json::to_string_pretty(&record).unwrap() + "\n",
    )
    .map_err(|e| format!("cannot write {out}/final_theta.json: {e}"))?;
    println!(
        "traffic-run: {} iterations; J: {j0:.6} -> {j:.6}; theta in {out}/final_theta.json",
        spec.iterations
    );
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 3 {
        eprintln!("usage: traffic-run SCENARIO OUT_DIR");
        return ExitCode::from(2);
    }
    match run(&args[1], &args[2]) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("traffic-run: {e}");
            ExitCode::FAILURE
        }
    }
}
