//! Running the jobs of an experiment: one run of a method on a scenario, evaluated by the
//! exact J every few iterations, all of them on a pool of workers, and their rows in data.csv.

use super::Method;
use common::learn::exact::Exact;
use common::protocol::env_core::episode_stream;
use common::protocol::scenario::ScenarioSpec;
use common::run::baselines::{dpg, sac, BaselineConfig};
use common::run::sim::InProcess;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// One run: a scenario (its seed set), a method, and the part of the report it belongs to.
#[derive(Clone)]
pub(super) struct Job {
    pub(super) part: String,
    pub(super) spec: ScenarioSpec,
    pub(super) method: Method,
}

/// Rows (iteration, J, ||grad J||, estimation error, environment steps so far) of one run.
pub(super) type Rows = Vec<[f64; 5]>;

/// Runs with their rows, keyed by (part, method family, setting, seed).
pub(super) type Results = BTreeMap<(String, String, String, u64), Rows>;

/// The exact J(theta) and ||grad J(theta)|| of an evaluation row.
fn j_and_grad_norm(exact: &Exact, theta: &common::model::params::Params) -> (f64, f64) {
    let ev = exact.evaluate(theta, true);
    (ev.objective, ev.gradient.expect("asked for").norm())
}

fn run_one(job: &Job, every: u64, bar: &indicatif::ProgressBar) -> Result<Rows, String> {
    let mut spec = job.spec.clone();
    let total = spec.iterations;
    let mut rows = Vec::new();
    match &job.method {
        Method::Dscp {
            kappa_p,
            variant,
            step,
        } => {
            spec.kappa_p = *kappa_p;
            spec.q_baseline = variant.baseline;
            spec.gradient_estimator = variant.estimator;
            spec.optimizer = variant.optimizer;
            spec.critic = variant.critic;
            spec.step_size = *step;
            let setup = Arc::new(spec.build().map_err(|e| e.to_string())?);
            let exact = Exact::new(setup.problem());
            let mut sim = InProcess::new(setup.clone());
            let eval = |theta: &common::model::params::Params| j_and_grad_norm(&exact, theta);
            let (j, g) = eval(&sim.thetas());
            rows.push([0.0, j, g, 0.0, 0.0]);
            let mut env_steps = 0u64;
            for t in 1..=total {
                let at = t % every == 0 || t == total;
                let before = at.then(|| sim.thetas());
                sim.run_iteration()?;
                env_steps += episode_stream(&setup, t).1.steps();
                bar.inc(1);
                if let Some(before) = before {
                    let (j, g) = eval(&sim.thetas());
                    let err = sim.estimation_error(&before).held;
                    rows.push([t as f64, j, g, err, env_steps as f64]);
                }
            }
        }
        Method::Sac { actor, critic } | Method::Dpg { actor, critic } => {
            spec.kappa_p = 0; // independent local policies
            let setup = Arc::new(spec.build().map_err(|e| e.to_string())?);
            let exact = Exact::new(setup.problem());
            let mut cfg = BaselineConfig::default_for(&setup);
            cfg.actor_rate = *actor;
            cfg.critic_rate = *critic;
            let per_iteration = cfg.episode_len as f64;
            let mut m = if matches!(job.method, Method::Sac { .. }) {
                sac(setup.clone(), cfg)
            } else {
                dpg(setup.clone(), cfg)
            };
            let eval = |theta: &common::model::params::Params| j_and_grad_norm(&exact, theta);
            let (j, g) = eval(m.thetas());
            rows.push([0.0, j, g, f64::NAN, 0.0]);
            for t in 1..=total {
                m.run_iteration();
                bar.inc(1);
                if t % every == 0 || t == total {
                    let (j, g) = eval(m.thetas());
                    rows.push([t as f64, j, g, f64::NAN, t as f64 * per_iteration]);
                }
            }
        }
    }
    Ok(rows)
}

/// Runs every job on `workers` threads, one progress bar over all their iterations.
pub(super) fn run_all(jobs: Vec<Job>, every: u64, workers: usize) -> Result<Results, String> {
    let total: u64 = jobs.iter().map(|j| j.spec.iterations).sum();
    // On a terminal: one bar over every iteration of every run, with the rate, the time left
    // and the latest final J; otherwise the plain line per finished run below.
    let bar = crate::run::progress_bar(total);
    let queue = Mutex::new(jobs.into_iter());
    let results: Mutex<Results> = Mutex::new(BTreeMap::new());
    let failure: Mutex<Option<String>> = Mutex::new(None);
    std::thread::scope(|sc| {
        for _ in 0..workers {
            sc.spawn(|| loop {
                let Some(job) = queue.lock().expect("queue").next() else {
                    break;
                };
                let started = std::time::Instant::now();
                let (family, setting) = (job.method.family(), job.method.setting());
                let seed = job.spec.seed;
                match run_one(&job, every, &bar) {
                    Ok(rows) => {
                        let line = format!(
                            "{}: {family} ({setting}) seed {seed}: final J {:.4} ({:.1} s)",
                            job.part,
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
                            .insert((job.part.clone(), family, setting, seed), rows);
                    }
                    Err(e) => {
                        *failure.lock().expect("failure") = Some(format!(
                            "{}: {family} ({setting}) seed {seed}: {e}",
                            job.part
                        ))
                    }
                }
            });
        }
    });
    bar.finish_and_clear();
    if let Some(e) = failure.into_inner().expect("failure") {
        return Err(e);
    }
    Ok(results.into_inner().expect("results"))
}

pub(super) fn jobs_for(
    part: &str,
    spec: &ScenarioSpec,
    methods: &[Method],
    seeds: u64,
    only: Option<&str>,
) -> Vec<Job> {
    methods
        .iter()
        .filter(|m| only.is_none_or(|o| m.family().starts_with(o)))
        .flat_map(|m| {
            (1..=seeds).map(move |seed| {
                let mut spec = spec.clone();
                spec.seed = seed;
                Job {
                    part: part.to_string(),
                    spec,
                    method: m.clone(),
                }
            })
        })
        .collect()
}

fn data_line(csv: &mut String, key: &(String, String, String, u64), r: &[f64; 5]) {
    let (p, f, st, seed) = key;
    let _ = writeln!(
        csv,
        "{p},{f},\"{st}\",{seed},{},{},{},{},{}",
        r[0], r[4], r[1], r[2], r[3]
    );
}

pub(super) fn write_data(out: &Path, results: &Results) -> Result<(), String> {
    let mut csv =
        String::from("part,method,setting,seed,iteration,env_steps,J,grad_norm,estimation_error\n");
    for (key, rows) in results {
        for r in rows {
            data_line(&mut csv, key, r);
        }
    }
    std::fs::write(out.join("data.csv"), csv).map_err(|e| e.to_string())
}
