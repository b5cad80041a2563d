//! `dscp experiment comparison|ablation|both`: the paper's Section VI over several seeds, in
//! parallel, into one folder: `data.csv` (every evaluation of every run), the figures (mean
//! line, shaded min-max band over seeds) and `report.md` (the claims, measured).

use crate::plot::{line_chart, Chart, Series};
use common::baselines::{dpg, sac, BaselineConfig, ExactAscent, LocalActorCritic};
use common::exact::Exact;
use common::q_baseline::QBaseline;
use common::scenario::{ScenarioSpec, Setup};
use common::sim::InProcess;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

#[derive(clap::Args)]
pub struct ExperimentArgs {
    /// comparison (Fig. 2, 3a, 3b), ablation (Fig. 4) or both.
    #[arg(value_parser = ["comparison", "ablation", "both"])]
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
    /// Steps of the exact-ascent reference (eta = 1).
    #[arg(long, default_value_t = 2000)]
    reference_steps: u64,
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Clone)]
enum Method {
    Dscp { kappa_p: u32, vr: bool },
    Sac,
    Dpg,
}

impl Method {
    fn label(&self) -> String {
        match self {
            Method::Dscp { kappa_p, vr: false } => format!("DSCP kappa_p={kappa_p}"),
            Method::Dscp { kappa_p, vr: true } => format!("DSCP-VR kappa_p={kappa_p}"),
            Method::Sac => "SAC".into(),
            Method::Dpg => "DPG".into(),
        }
    }
}

/// Rows (iteration, J, ||grad J||, estimation error) of one run.
type Rows = Vec<[f64; 4]>;

fn run_one(
    base: &ScenarioSpec,
    method: &Method,
    seed: u64,
    every: u64,
    bar: &indicatif::ProgressBar,
) -> Result<Rows, String> {
    let mut spec = base.clone();
    spec.seed = seed;
    let total = spec.iterations;
    let mut rows = Vec::new();
    match method {
        Method::Dscp { kappa_p, vr } => {
            spec.kappa_p = *kappa_p;
            if *vr {
                spec.q_baseline = QBaseline::RunningMean { rate: 0.01 };
            }
            let setup = Arc::new(spec.build().map_err(|e| e.to_string())?);
            let exact = Exact::new(&setup);
            let mut sim = InProcess::new(setup.clone());
            let eval = |theta: &common::params::Params| {
                let ev = exact.evaluate(theta, true);
                (ev.objective, ev.gradient.expect("asked for").norm())
            };
            let (j, g) = eval(&sim.thetas());
            rows.push([0.0, j, g, 0.0]);
            for t in 1..=total {
                let at = t % every == 0 || t == total;
                let before = at.then(|| sim.thetas());
                sim.run_iteration()?;
                bar.inc(1);
                if let Some(before) = before {
                    let (j, g) = eval(&sim.thetas());
                    rows.push([t as f64, j, g, sim.estimation_error(&before).held]);
                }
            }
        }
        Method::Sac | Method::Dpg => {
            spec.kappa_p = 0; // independent local policies
            let setup = Arc::new(spec.build().map_err(|e| e.to_string())?);
            let exact = Exact::new(&setup);
            let cfg = BaselineConfig::default_for(&setup);
            let mut m: LocalActorCritic = if matches!(method, Method::Sac) {
                sac(setup.clone(), cfg)
            } else {
                dpg(setup.clone(), cfg)
            };
            let eval = |m: &LocalActorCritic| {
                let ev = exact.evaluate(m.thetas(), true);
                (ev.objective, ev.gradient.expect("asked for").norm())
            };
            let (j, g) = eval(&m);
            rows.push([0.0, j, g, f64::NAN]);
            for t in 1..=total {
                m.run_iteration();
                bar.inc(1);
                if t % every == 0 || t == total {
                    let (j, g) = eval(&m);
                    rows.push([t as f64, j, g, f64::NAN]);
                }
            }
        }
    }
    Ok(rows)
}

/// The first iteration at which J has made 95% of its final improvement.
fn t95(rows: &Rows) -> f64 {
    let (j0, jf) = (rows[0][1], rows[rows.len() - 1][1]);
    if jf <= j0 {
        return f64::NAN;
    }
    rows.iter()
        .find(|r| r[1] - j0 >= 0.95 * (jf - j0))
        .map_or(f64::NAN, |r| r[0])
}

fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64
    } else {
        0.0
    };
    (m, var.sqrt())
}

pub fn experiment(a: &ExperimentArgs) -> Result<(), String> {
    let mut base = ScenarioSpec::from_file(&a.scenario).map_err(|e| e.to_string())?;
    if let Some(t) = a.iterations {
        base.iterations = t;
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("results/experiments").join(&a.name));
    std::fs::create_dir_all(&out).map_err(|e| format!("cannot create {}: {e}", out.display()))?;
    let comparison = a.name != "ablation";
    let ablation = a.name != "comparison";
    let mut methods = vec![Method::Dscp {
        kappa_p: 2,
        vr: false,
    }];
    if comparison {
        methods.extend([
            Method::Dscp {
                kappa_p: 2,
                vr: true,
            },
            Method::Sac,
            Method::Dpg,
        ]);
    }
    if ablation {
        methods.extend([
            Method::Dscp {
                kappa_p: 0,
                vr: false,
            },
            Method::Dscp {
                kappa_p: 1,
                vr: false,
            },
        ]);
    }
    let jobs: Vec<(Method, u64)> = methods
        .iter()
        .flat_map(|m| (1..=a.seeds).map(move |s| (m.clone(), s)))
        .collect();
    let workers = a
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    tracing::info!(
        "experiment {}: {} runs ({} methods x {} seeds) of {} iterations on {} workers; scenario {}",
        a.name,
        jobs.len(),
        methods.len(),
        a.seeds,
        base.iterations,
        workers,
        base.name
    );
    // On a terminal: one bar over every iteration of every run, with the rate, the time left
    // and the latest final J; otherwise the plain line per finished run below.
    let bar = crate::run::progress_bar(jobs.len() as u64 * base.iterations);
    let queue = Mutex::new(jobs.into_iter());
    let results: Mutex<BTreeMap<(String, u64), Rows>> = Mutex::new(BTreeMap::new());
    let failure: Mutex<Option<String>> = Mutex::new(None);
    std::thread::scope(|sc| {
        for _ in 0..workers {
            sc.spawn(|| loop {
                let Some((m, seed)) = queue.lock().expect("queue").next() else {
                    break;
                };
                let started = std::time::Instant::now();
                match run_one(&base, &m, seed, a.eval_every, &bar) {
                    Ok(rows) => {
                        let line = format!(
                            "{} seed {seed}: final J {:.4} ({:.1} s)",
                            m.label(),
                            rows[rows.len() - 1][1],
                            started.elapsed().as_secs_f64()
                        );
                        if bar.is_hidden() {
                            tracing::info!("{line}");
                        } else {
                            bar.set_message(line);
                        }
                        results
                            .lock()
                            .expect("results")
                            .insert((m.label(), seed), rows);
                    }
                    Err(e) => {
                        *failure.lock().expect("failure") =
                            Some(format!("{} seed {seed}: {e}", m.label()))
                    }
                }
            });
        }
    });
    bar.finish_and_clear();
    if let Some(e) = failure.into_inner().expect("failure") {
        return Err(e);
    }
    let results = results.into_inner().expect("results");
    // The exact reference (deterministic: one run).
    let reference = if comparison {
        let setup: Setup = base.build().map_err(|e| e.to_string())?;
        let mut r = ExactAscent::new(&setup, 1.0);
        for _ in 0..a.reference_steps {
            r.run_iteration();
        }
        Some(Exact::new(&setup).objective(&r.theta))
    } else {
        None
    };
    write_data(&out, &results)?;
    let by_method = group(&results);
    plots(
        &out,
        &by_method,
        reference,
        comparison,
        ablation,
        a.reference_steps,
    )?;
    let report = report(a, &base, &by_method, reference, comparison, ablation);
    std::fs::write(out.join("report.md"), &report).map_err(|e| e.to_string())?;
    println!("{report}");
    println!(
        "experiment {}: data, figures and report.md in {}",
        a.name,
        out.display()
    );
    Ok(())
}

fn group(results: &BTreeMap<(String, u64), Rows>) -> BTreeMap<String, Vec<Rows>> {
    let mut g: BTreeMap<String, Vec<Rows>> = BTreeMap::new();
    for ((m, _), rows) in results {
        g.entry(m.clone()).or_default().push(rows.clone());
    }
    g
}

fn write_data(out: &Path, results: &BTreeMap<(String, u64), Rows>) -> Result<(), String> {
    let mut csv = String::from("method,seed,iteration,J,grad_norm,estimation_error\n");
    for ((m, seed), rows) in results {
        for r in rows {
            let _ = writeln!(csv, "{m},{seed},{},{},{},{}", r[0], r[1], r[2], r[3]);
        }
    }
    std::fs::write(out.join("data.csv"), csv).map_err(|e| e.to_string())
}

/// Mean line and min-max band over seeds of column `col`.
fn series(label: &str, runs: &[Rows], col: usize) -> Series {
    let len = runs.iter().map(|r| r.len()).min().unwrap_or(0);
    let mut points = Vec::new();
    let mut band = Vec::new();
    for k in 0..len {
        let vals: Vec<f64> = runs.iter().map(|r| r[k][col]).collect();
        let mean = vals.iter().sum::<f64>() / vals.len() as f64;
        let (lo, hi) = vals
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        points.push((runs[0][k][0], mean));
        band.push((runs[0][k][0], lo, hi));
    }
    Series {
        name: label.to_string(),
        points,
        band: Some(band),
    }
}

fn plots(
    out: &Path,
    g: &BTreeMap<String, Vec<Rows>>,
    reference: Option<f64>,
    comparison: bool,
    ablation: bool,
    ref_steps: u64,
) -> Result<(), String> {
    let pick = |labels: &[&str], col: usize| -> Vec<Series> {
        labels
            .iter()
            .filter_map(|l| g.get(*l).map(|runs| series(l, runs, col)))
            .collect()
    };
    if comparison {
        line_chart(
            &out.join("fig2_J.svg"),
            &Chart {
                title: "Fig. 2: J(theta_t), mean and min-max over seeds",
                x_label: "iteration t",
                y_label: "J",
                log_y: false,
                references: reference
                    .map(|r| vec![(format!("exact ascent ({ref_steps} steps)"), r)])
                    .unwrap_or_default(),
            },
            &pick(&["DSCP kappa_p=2", "DSCP-VR kappa_p=2", "SAC", "DPG"], 1),
        )?;
        let dscp: Vec<Rows> = g["DSCP kappa_p=2"]
            .iter()
            .map(|r| r.iter().copied().filter(|x| x[0] > 0.0).collect())
            .collect();
        line_chart(
            &out.join("fig3a_estimation_error.svg"),
            &Chart {
                title: "Fig. 3a: (1/N^2) sum ||theta-hat^i_j - theta_j||, DSCP kappa_p = 2",
                x_label: "iteration t",
                y_label: "error",
                log_y: true,
                references: vec![],
            },
            &[series("DSCP kappa_p=2", &dscp, 3)],
        )?;
        line_chart(
            &out.join("fig3b_grad_norm.svg"),
            &Chart {
                title: "Fig. 3b: ||grad J(theta_t)||, DSCP kappa_p = 2",
                x_label: "iteration t",
                y_label: "norm",
                log_y: true,
                references: vec![],
            },
            &pick(&["DSCP kappa_p=2"], 2),
        )?;
    }
    if ablation {
        line_chart(
            &out.join("fig4_ablation.svg"),
            &Chart {
                title: "Fig. 4: J(theta_t) for kappa_p = 0, 1, 2",
                x_label: "iteration t",
                y_label: "J",
                log_y: false,
                references: vec![],
            },
            &pick(&["DSCP kappa_p=0", "DSCP kappa_p=1", "DSCP kappa_p=2"], 1),
        )?;
    }
    Ok(())
}

fn report(
    a: &ExperimentArgs,
    base: &ScenarioSpec,
    g: &BTreeMap<String, Vec<Rows>>,
    reference: Option<f64>,
    comparison: bool,
    ablation: bool,
) -> String {
    let stat = |label: &str| -> Option<((f64, f64), (f64, f64))> {
        let runs = g.get(label)?;
        let finals: Vec<f64> = runs.iter().map(|r| r[r.len() - 1][1]).collect();
        let t: Vec<f64> = runs.iter().map(t95).collect();
        Some((mean_sd(&finals), mean_sd(&t)))
    };
    let mut s = String::new();
    let _ = writeln!(s, "# Reproduction report: {}\n", a.name);
    let _ = writeln!(
        s,
        "Scenario `{}` ({}), {} iterations, {} seeds, evaluation every {} iterations (exact J). \
         Command: `dscp experiment {} --scenario {} --seeds {} --iterations {} --eval-every {}`.\n",
        base.name,
        a.scenario.display(),
        base.iterations,
        a.seeds,
        a.eval_every,
        a.name,
        a.scenario.display(),
        a.seeds,
        base.iterations,
        a.eval_every
    );
    let _ = writeln!(s, "| method | final J (mean +- sd) | iterations to 95% of the final improvement (mean +- sd) |\n|---|---|---|");
    for label in [
        "DSCP kappa_p=2",
        "DSCP-VR kappa_p=2",
        "SAC",
        "DPG",
        "DSCP kappa_p=1",
        "DSCP kappa_p=0",
    ] {
        if let Some(((jm, js), (tm, ts))) = stat(label) {
            let _ = writeln!(s, "| {label} | {jm:.4} +- {js:.4} | {tm:.0} +- {ts:.0} |");
        }
    }
    if let Some(r) = reference {
        let _ = writeln!(
            s,
            "| exact ascent (reference, {} steps of eta = 1) | {r:.4} | |",
            a.reference_steps
        );
    }
    let _ = writeln!(s, "\n## Claims\n");
    let j = |l: &str| stat(l).map_or(f64::NAN, |x| x.0 .0);
    let t = |l: &str| stat(l).map_or(f64::NAN, |x| x.1 .0);
    if comparison {
        let (d, sa, dp) = (j("DSCP kappa_p=2"), j("SAC"), j("DPG"));
        let ok = d > sa && d > dp;
        let _ = writeln!(
            s,
            "1. **DSCP (kappa_p = 2) beats SAC and DPG in J, converging faster.** Final J: DSCP {d:.4}, SAC {sa:.4}, DPG {dp:.4}; \
             95% of the improvement at {:.0} (DSCP), {:.0} (SAC), {:.0} (DPG) iterations. **{}**\n",
            t("DSCP kappa_p=2"),
            t("SAC"),
            t("DPG"),
            if ok { "Reproduced (in final J)." } else { "Not reproduced: DSCP's final J is not above both baselines'." }
        );
        let runs = &g["DSCP kappa_p=2"];
        let err_first = mean_sd(&runs.iter().map(|r| r[1][3]).collect::<Vec<_>>()).0;
        let err_peak = mean_sd(
            &runs
                .iter()
                .map(|r| r.iter().map(|x| x[3]).fold(0.0, f64::max))
                .collect::<Vec<_>>(),
        )
        .0;
        let err_last = mean_sd(&runs.iter().map(|r| r[r.len() - 1][3]).collect::<Vec<_>>()).0;
        let _ = writeln!(
            s,
            "2. **The estimation error goes to 0.** Mean over seeds: {err_first:.3e} at the first evaluation, peak {err_peak:.3e}, {err_last:.3e} at the end ({:.1}% of the peak). **{}**\n",
            100.0 * err_last / err_peak,
            if err_last < 0.2 * err_peak { "Reproduced (decays toward 0; with eta_t = a/(b+t) it shrinks like the steps)." } else { "Not reproduced: the error does not decay by 5x." }
        );
        let g_first = mean_sd(&runs.iter().map(|r| r[0][2]).collect::<Vec<_>>()).0;
        let g_last = mean_sd(&runs.iter().map(|r| r[r.len() - 1][2]).collect::<Vec<_>>()).0;
        let _ = writeln!(
            s,
            "3. **||grad J(theta_t)|| goes to 0.** Mean over seeds: {g_first:.3e} at theta = 0, {g_last:.3e} at the end ({:.1}%). **{}**\n",
            100.0 * g_last / g_first,
            if g_last < 0.25 * g_first { "Reproduced (it falls by more than 4x)." } else { "Not reproduced within this many iterations: it falls by less than 4x." }
        );
    }
    if ablation {
        let (t0, t1, t2) = (
            t("DSCP kappa_p=0"),
            t("DSCP kappa_p=1"),
            t("DSCP kappa_p=2"),
        );
        let _ = writeln!(
            s,
            "4. **kappa_p = 0, 1, 2 stabilise at about 5.6e3, 1.2e4, 2.0e4 iterations.** Measured (95% of the final improvement): {t0:.0}, {t1:.0}, {t2:.0}. **{}**\n",
            if t0 < t1 && t1 < t2 { "Reproduced in order (larger kappa_p, later)." } else { "Not reproduced: the order differs." }
        );
        let (j0, j1, j2) = (
            j("DSCP kappa_p=0"),
            j("DSCP kappa_p=1"),
            j("DSCP kappa_p=2"),
        );
        let _ = writeln!(
            s,
            "5. **Steady-state J improves with kappa_p, much from 0 to 1, little from 1 to 2.** Final J: {j0:.4}, {j1:.4}, {j2:.4} (gains {:.4} and {:.4}). **{}**\n",
            j1 - j0,
            j2 - j1,
            if j1 > j0 && j2 >= j1 - 0.02 && (j1 - j0) > (j2 - j1) { "Reproduced." } else { "Not reproduced as stated." }
        );
    }
    s
}
