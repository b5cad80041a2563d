//! `dscp experiment comparison|ablation|both|sweep|family|transfer|features|all`: the paper's
//! Section VI over several seeds, in parallel, into one folder: `data.csv` (every evaluation
//! of every run), the figures (mean line, shaded min-max band over seeds) and `report.md` (the
//! claims, measured). `sweep` chooses every method's step sizes, `family` tests claims 4 and 5
//! on a family of scenarios, `features` compares the table with a coarse feature class, and
//! `all` runs everything, the comparison at the sweep's winners.
//! This file decides which jobs each part runs and puts the report together; `methods.rs`
//! holds the methods and their settings, `runs.rs` runs the jobs, `summary.rs` summarises
//! them against J*, `report.rs` writes the tables and verdicts, `figures.rs` the SVGs.

mod figures;
mod methods;
mod report;
mod runs;
mod summary;

use methods::*;
use runs::*;
use summary::*;

use figures::plots;
use report::{claims, family_report, features_report, main_table, sweep_report, transfer_report};

use common::learn::exact::Exact;
use common::protocol::scenario::{EnvSpec, ScenarioSpec, Setup};
use common::run::baselines::ExactAscent;
use std::fmt::Write as _;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct ExperimentArgs {
    /// comparison (Fig. 2, 3a, 3b), ablation (Fig. 4), both, sweep (step sizes), family
    /// (claims 4 and 5 across scenarios), transfer (the comparison on the `--transfer`
    /// scenarios, not swept on) or all (sweep, then the rest at its winners).
    /// features (the one-hot class against a coarse feature class, `--feature-map`).
    #[arg(value_parser = ["comparison", "ablation", "both", "sweep", "family", "transfer", "features", "all"])]
    name: String,
    #[arg(long, default_value = "scenarios/paper-path-planning.json")]
    scenario: PathBuf,
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    #[arg(long)]
    iterations: Option<u64>,
    #[arg(long, default_value_t = 200)]
    eval_every: u64,
    /// Parallel runs (default: the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Steps of the exact-ascent reference curve (eta = 1).
    #[arg(long, default_value_t = 2000)]
    reference_steps: u64,
    /// Exact evaluations allowed for J* (Armijo ascent to ||grad J|| < 1e-4, steps up to 64).
    #[arg(long, default_value_t = 20_000)]
    optimum_evaluations: u64,
    #[arg(long)]
    out: Option<PathBuf>,
    /// Run only the methods whose label starts with this (for example `DSCP-ES` or `DPG`);
    /// the report then covers those alone.
    #[arg(long)]
    only: Option<String>,
    /// The scenarios of `transfer`, each run at the paper scenario's settings.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "scenarios/sensor-scheduling.json,scenarios/power-control.json"
    )]
    transfer: Vec<PathBuf>,
    /// Seeds per method on each `transfer` scenario.
    #[arg(long, default_value_t = 3)]
    transfer_seeds: u64,
    /// The coarse feature class of `features`, against `one_hot` (default: the first map
    /// the scenario's environment names: `distance` for path planning).
    #[arg(long)]
    feature_map: Option<String>,
}

/// The policy classes of `features`: the scenario with `one_hot`, and with `map` (or the
/// first map its environment names), each a part of the report named `features <map>`.
fn feature_classes(
    base: &ScenarioSpec,
    map: Option<&str>,
) -> Result<Vec<(String, ScenarioSpec)>, String> {
    let map = match map {
        Some(m) => m.to_string(),
        None => {
            let setup = base.build().map_err(|e| e.to_string())?;
            let names = setup.env.feature_names();
            names.first().map(|n| n.0.to_string()).ok_or_else(|| {
                format!(
                    "experiment features: {} names no feature map; give --feature-map",
                    setup.env.name()
                )
            })?
        }
    };
    let mut out = Vec::new();
    for name in ["one_hot", map.as_str()] {
        let mut spec = base.clone();
        spec.features = common::model::features::FeatureSpec::named(name);
        spec.build()
            .map_err(|e| format!("experiment features, class {name}: {e}"))?;
        out.push((format!("features {name}"), spec));
    }
    Ok(out)
}

/// One scenario of the family.
struct Member {
    name: String,
    w_c: f64,
    w_self: f64,
    spec: ScenarioSpec,
}

/// The scenarios of the family for claims 4 and 5: the base scenario with collision weight
/// w_c and self weight w_self changed (path planning only).
fn family_specs(base: &ScenarioSpec) -> Result<Vec<Member>, String> {
    let mut out = Vec::new();
    for w_c in [0.5, 2.0, 5.0] {
        for w_self in [0.9, 0.5] {
            let mut s = base.clone();
            match &mut s.environment {
                EnvSpec::PathPlanning(p) => p.w_c = w_c,
                _ => return Err("experiment family: the scenario must be path planning".into()),
            }
            s.policy_self_weight = w_self;
            out.push(Member {
                name: format!("family w_c={w_c} w_self={w_self}"),
                w_c,
                w_self,
                spec: s,
            });
        }
    }
    Ok(out)
}

pub fn experiment(a: &ExperimentArgs) -> Result<(), String> {
    let started = std::time::Instant::now();
    let mut base = ScenarioSpec::from_file(&a.scenario).map_err(|e| e.to_string())?;
    if let Some(t) = a.iterations {
        base.iterations = t;
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("results/experiments").join(&a.name));
    std::fs::create_dir_all(&out).map_err(|e| format!("cannot create {}: {e}", out.display()))?;
    let n = a.name.as_str();
    let sweep = matches!(n, "sweep" | "all");
    let comparison = matches!(n, "comparison" | "both" | "all");
    let ablation = matches!(n, "ablation" | "both" | "all");
    let family = matches!(n, "family" | "all");
    let transfer = matches!(n, "transfer" | "all");
    let features = matches!(n, "features" | "all");
    let workers = a
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    tracing::info!(
        "experiment {n}: {} seeds of {} iterations on {workers} workers; scenario {}",
        a.seeds,
        base.iterations,
        base.name
    );
    // J* of the class the DSCP rows of the comparison run (kappa_p = 2), whatever the file's
    // kappa_p (the ablation's rows are measured against the same J*).
    let opt = optimum(
        &ScenarioSpec {
            kappa_p: 2,
            ..base.clone()
        },
        a.optimum_evaluations,
    )?;
    tracing::info!(
        "J(0) = {:.6}, J* = {:.6} ({} ascent steps)",
        opt.j0,
        opt.j_star,
        opt.steps
    );
    let mut report = String::new();
    let _ = writeln!(report, "# Reproduction report: {n}\n");
    let _ = writeln!(
        report,
        "Scenario `{}` ({}), {} iterations, {} seeds, evaluation every {} iterations (exact J). \
         Command: `dscp experiment {n} --scenario {} --seeds {} --iterations {} --eval-every {}`.\n",
        base.name,
        a.scenario.display(),
        base.iterations,
        a.seeds,
        a.eval_every,
        a.scenario.display(),
        a.seeds,
        base.iterations,
        a.eval_every
    );
    let _ = writeln!(
        report,
        "J(0) = {:.5}; J* = {:.5}, the optimum of the kappa_p = 2 policy class, the class of the DSCP rows \
         of the comparison (exact Armijo ascent, {} steps, ||grad J|| {} 1e-4; SAC and DPG run independent \
         policies, kappa_p = 0, and the ablation's rows are measured against the same J*); J* - J(0) = {:.4}. \
         \"Fraction\" is (J - J(0)) / (J* - J(0)).\n",
        opt.j0,
        opt.j_star,
        opt.steps,
        if opt.converged { "<" } else { "not yet <" },
        opt.j_star - opt.j0
    );
    let mut all = Results::new();
    let mut settings = Settings::recorded();
    if sweep {
        let results = run_all(
            jobs_for("sweep", &base, &sweep_methods(), a.seeds, a.only.as_deref()),
            a.eval_every,
            workers,
        )?;
        let p = part(&results, "sweep", opt);
        settings = sweep_report(&mut report, &p, settings);
        all.extend(results);
    }
    if comparison || ablation {
        let mut methods = Vec::new();
        if comparison {
            methods.extend(compared(&settings));
        }
        if ablation {
            for kp in [0, 1] {
                methods.push(Method::paper(kp, &settings));
            }
            if !comparison {
                methods.push(Method::paper(2, &settings));
            }
            for kp in [0, 1] {
                methods.push(Method::vr(kp, &settings));
                methods.push(Method::dscp(kp, ES_VR, &settings));
            }
            if !comparison {
                methods.push(Method::vr(2, &settings));
                methods.push(Method::dscp(2, ES_VR, &settings));
            }
        }
        let results = run_all(
            jobs_for("main", &base, &methods, a.seeds, a.only.as_deref()),
            a.eval_every,
            workers,
        )?;
        let p = part(&results, "main", opt);
        let reference = exact_curve(&base, a.reference_steps, a.eval_every)?;
        main_table(&mut report, &p, &reference, a.reference_steps);
        plots(&out, &p, &reference, opt, comparison, ablation)?;
        claims(&mut report, &p, comparison, ablation);
        all.extend(results);
    }
    if family {
        let specs = family_specs(&base)?;
        let mut jobs = Vec::new();
        let mut methods = Vec::new();
        for kp in [0, 1, 2] {
            methods.push(Method::paper(kp, &settings));
            methods.push(Method::vr(kp, &settings));
        }
        for m in &specs {
            jobs.extend(jobs_for(
                &m.name,
                &m.spec,
                &methods,
                a.seeds,
                a.only.as_deref(),
            ));
        }
        let results = run_all(jobs, a.eval_every, workers)?;
        let mut rows = Vec::new();
        for m in &specs {
            let o = optimum(&m.spec, a.optimum_evaluations)?;
            rows.push((m, o, part(&results, &m.name, o)));
        }
        family_report(&mut report, &rows, a.seeds);
        all.extend(results);
    }
    if transfer {
        let mut rows = Vec::new();
        let mut jobs = Vec::new();
        let mut specs = Vec::new();
        for path in &a.transfer {
            let mut spec = ScenarioSpec::from_file(path)
                .map_err(|e| format!("--transfer {}: {e}", path.display()))?;
            spec.iterations = base.iterations;
            let name = format!("transfer {}", spec.name);
            jobs.extend(jobs_for(
                &name,
                &spec,
                &compared(&settings),
                a.transfer_seeds,
                a.only.as_deref(),
            ));
            specs.push((name, spec));
        }
        let results = run_all(jobs, a.eval_every, workers)?;
        for (name, spec) in specs {
            // J* of the class the DSCP rows run (kappa_p = 2), whatever the file's kappa_p.
            let mut class = spec.clone();
            class.kappa_p = 2;
            let o = optimum(&class, a.optimum_evaluations)?;
            let p = part(&results, &name, o);
            rows.push((spec.name.clone(), o, p));
        }
        transfer_report(&mut report, &rows, a.transfer_seeds);
        all.extend(results);
    }
    if features {
        let classes = feature_classes(&base, a.feature_map.as_deref())?;
        let methods = [
            Method::paper(2, &settings),
            Method::dscp(2, ES_VR_ADAM, &settings),
            dpg_of(&settings),
        ];
        let mut jobs = Vec::new();
        for (name, spec) in &classes {
            jobs.extend(jobs_for(name, spec, &methods, a.seeds, a.only.as_deref()));
        }
        let results = run_all(jobs, a.eval_every, workers)?;
        let mut rows = Vec::new();
        for (name, spec) in &classes {
            let mut class = spec.clone();
            class.kappa_p = 2;
            let o = optimum(&class, a.optimum_evaluations)?;
            let d = class.build().map_err(|e| e.to_string())?.dim();
            rows.push((name.clone(), d, o, part(&results, name, o)));
        }
        features_report(&mut report, &rows, opt, a.seeds);
        all.extend(results);
    }
    write_data(&out, &all)?;
    let _ = writeln!(
        report,
        "\nWall time of this command: {:.0} s on {workers} workers.",
        started.elapsed().as_secs_f64()
    );
    std::fs::write(out.join("report.md"), &report).map_err(|e| e.to_string())?;
    println!("{report}");
    println!(
        "experiment {n}: data, figures and report.md in {}",
        out.display()
    );
    Ok(())
}

/// The exact-ascent reference curve (eta = 1): (step, J) every `every` steps.
fn exact_curve(base: &ScenarioSpec, steps: u64, every: u64) -> Result<Vec<(f64, f64)>, String> {
    let setup: Setup = base.build().map_err(|e| e.to_string())?;
    let mut r = ExactAscent::new(&setup, 1.0);
    let mut curve = Vec::new();
    for k in 0..steps {
        let (j, _) = r.run_iteration();
        if k % every == 0 {
            curve.push((k as f64, j));
        }
    }
    curve.push((
        steps as f64,
        Exact::new(setup.problem()).objective(&r.theta),
    ));
    Ok(curve)
}
