//! `dscp run`: Algorithm 1 for N agent cores and the environment in one process, over the
//! simulated network, with the exact evaluator every few iterations. Writes a run folder:
//! - `config.json`: the scenario as run (after overrides) and every runner setting;
//! - `metrics.csv`: see `METRICS_HEADER`;
//! - `final_theta.json`: theta_i of every agent (f64 exact), with the scenario hash;
//! - `checkpoint.json`: the agents' state and the rows so far, at every evaluation point
//!   (atomic write); `dscp run --resume` continues from it, bit-identically;
//! - `summary.json`, and the plots `J.svg`, `grad_norm.svg`, `estimation_error.svg`.

use crate::plot::{line_chart, Chart, Series};
use crate::policy_eval::PolicyEval;
use crate::remote_model::{ModelOptions, RemoteModel};
use common::learn::exact::Exact;
use common::model::params::Params;
use common::protocol::agent::AgentCheckpoint;
use common::protocol::scenario::{ScenarioSpec, Setup};
use common::run::sim::{InProcess, Transport};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use common::protocol::epochs::EpochSetups;
use common::protocol::membership::Membership;
use common::run::metrics::{csv_row, EstimationError, Row, METRICS_HEADER};
use common::run::record::{theta_record, write_json};

#[derive(Clone, Debug, Serialize)]
pub struct RunOptions {
    pub scenario: PathBuf,
    pub out: Option<PathBuf>,
    pub eval_every: u64,
    pub json_transport: bool,
    /// Continue from the run folder's checkpoint.json.
    pub resume: bool,
    /// A recorded membership.jsonl to replay instead of the scenario's schedule.
    pub membership: Option<PathBuf>,
    /// How a served scenario's model is reached (none for the other kinds).
    pub model: Option<ModelOptions>,
    /// `--policy-eval CMD` and its every K (policy_eval.rs).
    pub policy_eval: Option<(String, u64)>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub scenario: String,
    pub scenario_hash: String,
    pub iterations: u64,
    pub final_j: f64,
    pub initial_j: f64,
    pub final_grad_norm: f64,
    pub final_estimation_error: f64,
    /// Over the pairs j in N^{2 kappa_p}_i (metrics.rs).
    pub final_estimation_error_used: f64,
    /// The mean sampled return of the last window (metrics.rs J_mc) and its standard error:
    /// what a served model's run reports, having no exact J.
    pub final_j_mc: (f64, f64),
    pub wall_time_s: f64,
    pub iterations_per_s: f64,
    pub messages: u64,
    pub dropped: u64,
    pub run_dir: String,
}

pub fn default_run_dir(spec: &ScenarioSpec) -> PathBuf {
    PathBuf::from("results").join(format!(
        "{}-kp{}-seed{}-inprocess",
        spec.name, spec.kappa_p, spec.seed
    ))
}

/// Runs `spec`, whose `setup` the caller built (a served scenario too: its model is reached
/// over Zenoh, remote_model.rs; the caller chose `opts.model` and `opts.policy_eval` from it).
pub fn run(spec: ScenarioSpec, setup: Arc<Setup>, opts: &RunOptions) -> Result<Summary, String> {
    let dir = opts.out.clone().unwrap_or_else(|| default_run_dir(&spec));
    std::fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let membership = match &opts.membership {
        Some(file) => {
            let text = std::fs::read_to_string(file)
                .map_err(|e| format!("cannot read {}: {e}", file.display()))?;
            Membership::from_jsonl(&text, &file.display().to_string()).map_err(|e| e.to_string())?
        }
        None => spec
            .membership()
            .map_err(|e| format!("scenario {}: {e}", opts.scenario.display()))?,
    };
    if opts.resume {
        // The schedule resumed must be the one the run began with.
        let file = dir.join("membership.jsonl");
        match std::fs::read_to_string(&file) {
            Ok(before) if before != membership.to_jsonl() => {
                return Err(format!(
                    "--resume: {} is not the membership of this run's start (give the same --membership, or none for the scenario's own)",
                    file.display()
                ))
            }
            Err(e) if !membership.is_fixed() => {
                return Err(format!(
                    "nothing to resume: cannot read {}: {e}",
                    file.display()
                ))
            }
            _ => {}
        }
    }
    std::fs::write(dir.join("membership.jsonl"), membership.to_jsonl()).map_err(|e| {
        format!(
            "cannot write {}: {e}",
            dir.join("membership.jsonl").display()
        )
    })?;
    let epochs = EpochSetups::new(setup.clone(), &membership)
        .map_err(|e| format!("{}: {e}", dir.display()))?;
    // Exact J and its gradient are per epoch, over the members of the epoch in force.
    // A served model has no tables to evaluate: J and its gradient are NaN, J_mc is measured.
    let exact: Vec<Option<Exact>> = epochs
        .all()
        .iter()
        .map(|s| s.env.served().is_none().then(|| Exact::new(s.problem())))
        .collect();
    let horizon = exact[0].as_ref().map(|e| e.horizon());
    write_json(
        &dir.join("config.json"),
        &config_record(&setup, opts, horizon),
    )?;
    log_hyperparameters(&setup, opts, &dir);

    // Held to the end of the run: dropping it stops the model it started.
    let remote = match (setup.env.served(), &opts.model) {
        (Some(_), Some(m)) => Some(RemoteModel::start(&setup, m, &dir)?),
        _ => None,
    };
    let (mut sim, mut rows, wall_offset) = if opts.resume {
        let cp = read_checkpoint(&dir, &setup, &epochs)?;
        tracing::info!(
            "resuming {} after iteration {}",
            dir.display(),
            cp.completed
        );
        let sim = if epochs.is_fixed() {
            InProcess::restore(setup.clone(), cp.agents)
        } else {
            InProcess::restore_with_epochs(&epochs, cp.completed, cp.agents)
        };
        (
            sim.map_err(|e| format!("{}: checkpoint.json: {e}", dir.display()))?,
            cp.rows,
            cp.wall_time_s,
        )
    } else {
        (InProcess::with_epochs(&epochs), Vec::new(), 0.0)
    };
    if opts.json_transport {
        sim.set_transport(Transport::Json);
    }
    if let Some(r) = &remote {
        sim.set_model(r.model());
    }
    let total = spec.iterations;
    let every = opts.eval_every.max(1);
    let started = Instant::now();
    let elapsed = || wall_offset + started.elapsed().as_secs_f64();
    let evaluate =
        |sim: &InProcess, t: u64, theta: &Params, err: EstimationError, mc: (f64, f64)| -> Row {
            let epoch = sim.setup();
            let (j, gn) = match &exact[epochs.index_at(t)] {
                Some(ex) => {
                    let ev = ex.evaluate(theta, true);
                    (ev.objective, ev.gradient.expect("asked for").norm())
                }
                None => (f64::NAN, f64::NAN),
            };
            [
                t as f64,
                j,
                gn,
                err.held,
                elapsed(),
                err.used,
                mc.0,
                mc.1,
                epoch.first as f64,
                epoch.n_members() as f64,
            ]
        };
    if rows.is_empty() {
        let none = (f64::NAN, f64::NAN);
        rows.push(evaluate(
            &sim,
            0,
            &sim.thetas(),
            EstimationError::default(),
            none,
        ));
    }
    // Evaluation points are checkpoints, and each row empties the window: it needs no saving.
    let mut returns = common::run::metrics::ReturnWindow::default();
    let metrics_path = dir.join("metrics.csv");
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&metrics_path)
            .map_err(|e| format!("cannot write {}: {e}", metrics_path.display()))?,
    );
    writeln!(csv, "{METRICS_HEADER}").map_err(|e| e.to_string())?;
    for r in &rows {
        write_row(&mut csv, r)?;
    }
    let mut policy_eval = match &opts.policy_eval {
        Some((cmd, every)) => Some(PolicyEval::new(cmd.clone(), *every, &dir)?),
        None => None,
    };
    if let Some(pe) = policy_eval.as_mut().filter(|_| !opts.resume) {
        pe.start_afresh();
        pe.evaluate(&setup, &sim.thetas(), 0, elapsed())?;
    }
    let initial_j = rows[0][1];
    let bar = progress_bar(total);
    bar.set_position(sim.completed());
    for t in sim.completed() + 1..=total {
        let at_eval = t % every == 0 || t == total;
        let theta_t = at_eval.then(|| sim.thetas_at_next());
        sim.run_iteration()
            .map_err(|e| format!("{}: {e}", dir.display()))?;
        if let Some(g) = sim.env().last_return() {
            returns.push(t, g);
        }
        if let Some(theta_t) = theta_t {
            let mc = returns.take(common::run::metrics::previous_point(t, every), t);
            let row = evaluate(&sim, t, &sim.thetas(), sim.estimation_error(&theta_t), mc);
            write_row(&mut csv, &row)?;
            csv.flush().map_err(|e| e.to_string())?;
            rows.push(row);
            // Every evaluation point is also a durable checkpoint (written atomically).
            write_checkpoint(&dir, &setup, &sim, &rows, elapsed())?;
            let [_, j, gn, err, ..] = row;
            bar.set_message(format!("J = {j:.4}"));
            if bar.is_hidden() && (t % (total / 10).max(1) == 0 || t == total) {
                tracing::info!("iteration {t}/{total}: J = {j:.6}, ||grad J|| = {gn:.4e}, estimation error = {err:.3e}");
            }
        }
        if let Some(pe) = policy_eval.as_mut().filter(|pe| pe.due(t, total)) {
            pe.evaluate(&setup, &sim.thetas(), t, elapsed())?;
        }
        bar.inc(1);
    }
    let last = *rows.last().expect("row 0 at least");
    bar.finish_and_clear();
    csv.flush().map_err(|e| e.to_string())?;
    let wall = elapsed();
    let thetas = sim.thetas();
    write_json(
        &dir.join("final_theta.json"),
        &theta_record(&setup, &thetas, total),
    )?;
    plot_rows(&dir, &rows, &setup.spec.name)?;
    if let Some(pe) = &policy_eval {
        pe.plot(&setup.spec.name)?;
    }
    let summary = Summary {
        scenario: setup.spec.name.clone(),
        scenario_hash: setup.hash.clone(),
        iterations: total,
        final_j: last[1],
        initial_j,
        final_j_mc: (last[6], last[7]),
        final_grad_norm: last[2],
        final_estimation_error: last[3],
        final_estimation_error_used: last[5],
        wall_time_s: wall,
        iterations_per_s: (total as f64 - rows[0][0]) / wall,
        messages: sim.stats().messages,
        dropped: sim.stats().dropped,
        run_dir: dir.display().to_string(),
    };
    write_json(&dir.join("summary.json"), &summary)?;
    if sim.stats().dropped > 0 {
        return Err(format!(
            "{} inputs were dropped in a clean run: {:?}",
            sim.stats().dropped,
            sim.stats().drop_reasons
        ));
    }
    Ok(summary)
}

fn write_row(csv: &mut dyn Write, r: &Row) -> Result<(), String> {
    writeln!(csv, "{}", csv_row(r)).map_err(|e| e.to_string())
}

/// The durable state of an in-process run at an evaluation point.
#[derive(Serialize, Deserialize)]
struct RunCheckpoint {
    scenario_hash: String,
    completed: u64,
    wall_time_s: f64,
    /// metrics.csv rows so far (`common::run::metrics::METRICS_HEADER`).
    #[serde(with = "common::run::metrics::rows_serde")]
    rows: Vec<Row>,
    agents: Vec<AgentCheckpoint>,
}

fn write_checkpoint(
    dir: &Path,
    s: &Setup,
    sim: &InProcess,
    rows: &[Row],
    wall: f64,
) -> Result<(), String> {
    let cp = RunCheckpoint {
        scenario_hash: s.hash.clone(),
        completed: sim.completed(),
        wall_time_s: wall,
        rows: rows.to_vec(),
        agents: sim.checkpoints(),
    };
    let path = dir.join("checkpoint.json");
    let tmp = dir.join("checkpoint.json.tmp");
    let text = serde_json::to_string(&cp).map_err(|e| e.to_string())?;
    std::fs::write(&tmp, text).map_err(|e| format!("cannot write {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, &path)
        .map_err(|e| format!("cannot rename {} to {}: {e}", tmp.display(), path.display()))
}

fn read_checkpoint(dir: &Path, s: &Setup, epochs: &EpochSetups) -> Result<RunCheckpoint, String> {
    let path = dir.join("checkpoint.json");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| format!("nothing to resume: cannot read {}: {e}", path.display()))?;
    let cp: RunCheckpoint =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    if cp.scenario_hash != s.hash {
        return Err(format!(
            "{}: written for scenario hash {}, but this scenario (after overrides) hashes to {}",
            path.display(),
            cp.scenario_hash,
            s.hash
        ));
    }
    // Under membership changes an agent that left holds its last iteration
    // (`InProcess::restore_with_epochs` checks each).
    if !epochs.is_fixed() {
        return Ok(cp);
    }
    if cp.agents.len() != s.n()
        || cp
            .agents
            .iter()
            .enumerate()
            .any(|(i, a)| a.id != i || a.completed != cp.completed)
    {
        return Err(format!(
            "{}: the agents' checkpoints do not match {} agents at iteration {}",
            path.display(),
            s.n(),
            cp.completed
        ));
    }
    Ok(cp)
}

/// A progress bar with the rate, the time left and a message (the latest J); hidden when
/// stderr is not a terminal, where callers log plain lines instead.
pub(crate) fn progress_bar(total: u64) -> ProgressBar {
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:40} {pos}/{len} iterations  {per_sec}  eta {eta}  {msg}",
        )
        .expect("a valid template"),
    );
    bar
}

fn log_hyperparameters(s: &Setup, opts: &RunOptions, dir: &Path) {
    let sp = &s.spec;
    tracing::info!(
        "run {}: scenario {} (hash {}), N = {}, d = {}, env = {}, gamma = {}, kappa_p = {}, kappa_r = {}, \
         w_self = {}, step size {:?}, estimates {:?}, q_baseline {:?}, gradient estimator {:?}, optimizer {:?}, theta_1 = {}, iterations = {}, seed = {}, eval every {}, transport {}",
        dir.display(),
        sp.name,
        s.hash,
        s.n(),
        s.dim(),
        s.env.name(),
        sp.gamma,
        sp.kappa_p,
        sp.kappa_r,
        sp.policy_self_weight,
        sp.step_size,
        sp.estimates,
        sp.q_baseline,
        sp.gradient_estimator,
        sp.optimizer,
        if sp.initial_theta.is_some() {
            "the scenario's initial_theta"
        } else {
            "0"
        },
        sp.iterations,
        sp.seed,
        opts.eval_every,
        if opts.json_transport { "json" } else { "direct" }
    );
}

fn config_record(s: &Setup, opts: &RunOptions, horizon: Option<usize>) -> serde_json::Value {
    serde_json::json!({
        "scenario": s.spec,
        "scenario_file": opts.scenario,
        "scenario_hash": s.hash,
        "runner": {
            "kind": "in-process",
            "eval_every": opts.eval_every,
            "transport": if opts.json_transport { "json" } else { "direct" },
            "exact_horizon_H": horizon,
            "model": opts.model,
        },
        "derived": {
            "n_agents": s.n(),
            "d": s.dim(),
            "reward_radius": s.reward_radius(),
            "mean_T1": s.gamma() / (1.0 - s.gamma()),
            "mean_T2": s.gamma().sqrt() / (1.0 - s.gamma().sqrt()),
            "graph_edges": s.graph.edges(),
        },
        "schema_version": common::protocol::wire::SCHEMA_VERSION,
        "dscp_version": env!("CARGO_PKG_VERSION"),
    })
}

/// Reads metrics.csv rows as [iteration, J, grad_norm, estimation_error,
/// estimation_error_used] (NaN where a file of an older run lacks the last column).
/// The rows of a metrics.csv (columns it lacks, as in files of older versions, are NaN).
pub fn read_metrics(path: &Path) -> Result<Vec<Row>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    if !header.starts_with("iteration,J,grad_norm,estimation_error") {
        return Err(format!("{}: unexpected header `{header}`", path.display()));
    }
    lines
        .enumerate()
        .map(|(k, line)| {
            let v: Vec<f64> = line
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|e| format!("{}: line {}: {e}", path.display(), k + 2))?;
            if v.len() < 4 {
                return Err(format!(
                    "{}: line {}: expected at least 4 columns",
                    path.display(),
                    k + 2
                ));
            }
            let mut row = [f64::NAN; common::run::metrics::ROW_LEN];
            for (x, v) in row.iter_mut().zip(v) {
                *x = v;
            }
            Ok(row)
        })
        .collect()
}

/// The three curves of the paper's Fig. 2, 3a and 3b for one run.
/// J.svg, grad_norm.svg and estimation_error.svg of a run's rows. Without an exact J (a
/// served model, or telemetry off) J.svg shows the Monte Carlo J with a band of two standard
/// errors, and there is no grad_norm.svg (nor, with telemetry off, estimation_error.svg).
pub fn plot_rows(dir: &Path, rows: &[Row], name: &str) -> Result<(), String> {
    // Where a membership epoch begins (the `epoch` column: its first iteration).
    let mut changes: Vec<f64> = rows.iter().map(|r| r[8]).filter(|&e| e > 1.0).collect();
    changes.dedup();
    let series = |col: usize, label: &str| {
        vec![Series {
            name: label.to_string(),
            points: rows.iter().map(|r| (r[0], r[col])).collect(),
            band: None,
        }]
    };
    let exact = rows.iter().any(|r| r[1].is_finite());
    if exact {
        line_chart(
            &dir.join("J.svg"),
            &Chart {
                title: &format!("{name}: J(theta_t), exact"),
                x_label: "iteration t",
                y_label: "J",
                log_y: false,
                references: vec![],
                changes: changes.clone(),
            },
            &series(1, "DSCP"),
        )?;
        line_chart(
            &dir.join("grad_norm.svg"),
            &Chart {
                title: &format!("{name}: ||grad J(theta_t)||"),
                x_label: "iteration t",
                y_label: "norm",
                log_y: true,
                references: vec![],
                changes: changes.clone(),
            },
            &series(2, "DSCP"),
        )?;
    } else {
        let mc: Vec<&Row> = rows.iter().filter(|r| r[6].is_finite()).collect();
        line_chart(
            &dir.join("J.svg"),
            &Chart {
                title: &format!("{name}: Monte Carlo J of the episodes (+- 2 s.e.)"),
                x_label: "iteration t",
                y_label: "J (Monte Carlo)",
                log_y: false,
                references: vec![],
                changes: changes.clone(),
            },
            &[Series {
                name: "DSCP".into(),
                points: mc.iter().map(|r| (r[0], r[6])).collect(),
                band: Some(
                    mc.iter()
                        .map(|r| {
                            let se = if r[7].is_finite() { r[7] } else { 0.0 };
                            (r[0], r[6] - 2.0 * se, r[6] + 2.0 * se)
                        })
                        .collect(),
                ),
            }],
        )?;
    }
    let err_rows: Vec<[f64; 5]> = rows
        .iter()
        .filter(|r| r[0] > 0.0)
        .map(|r| [r[0], r[1], r[2], r[3], r[5]])
        .collect();
    if !err_rows.iter().any(|r| r[3].is_finite()) {
        // Telemetry off: the estimates were never seen, so there is no estimation_error.svg.
        return Ok(());
    }
    let mut errors = vec![Series {
        name: "all pairs estimated".into(),
        points: err_rows.iter().map(|r| (r[0], r[3])).collect(),
        band: None,
    }];
    if err_rows.iter().all(|r| r[4].is_finite()) {
        errors.push(Series {
            name: "pairs the updates read (j in N^(2 kappa_p)_i)".into(),
            points: err_rows.iter().map(|r| (r[0], r[4])).collect(),
            band: None,
        });
    }
    line_chart(
        &dir.join("estimation_error.svg"),
        &Chart {
            title: &format!("{name}: mean ||theta-hat^i_j - theta_j||"),
            x_label: "iteration t",
            y_label: "error",
            log_y: true,
            references: vec![],
            changes: changes.clone(),
        },
        &errors,
    )
}
