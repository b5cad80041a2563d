//! `--policy-eval CMD`: the policy judged by a program of the problem's own every K
//! iterations and at the end, where no exact J exists (a served model's simulator driven
//! through a whole demand: tools/sumo_model.py's delay per vehicle). At each point the run
//! writes theta_t to `<run>/policy_eval/theta-<t>.json` (final_theta.json's format) and runs
//! `sh -c CMD` with DSCP_THETA (that file), DSCP_ITERATION (t) and DSCP_EVAL_OUT set; the
//! command writes a JSON object of numbers to DSCP_EVAL_OUT, or a list of them (one per seed:
//! averaged). Each becomes a row of `<run>/policy_eval.csv` (iteration, wall_time_s, the
//! numbers in the columns of the first answer) and a plot per column. The command sees
//! theta only: it cannot change the run, whose bits stay those of a run without it.
//!
//! A deployed run (`env-server --theta-snapshots`) writes the same snapshots at its monitor
//! points, and `dscp policy-eval RUN` judges them afterwards (or while it runs) with the same
//! command into the same file: the env-server never waits for a judge.

use crate::plot::{line_chart, Chart, Series};
use common::model::params::Params;
use common::protocol::scenario::Setup;
use common::run::record;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

pub struct PolicyEval {
    command: String,
    pub every: u64,
    dir: PathBuf,
    columns: Option<Vec<String>>,
}

const CSV: &str = record::JUDGED;

impl PolicyEval {
    /// `dir`: the run folder. A resumed run keeps the rows it had (their columns too).
    pub fn new(command: String, every: u64, dir: &Path) -> Result<PolicyEval, String> {
        let folder = dir.join("policy_eval");
        std::fs::create_dir_all(&folder)
            .map_err(|e| format!("cannot create {}: {e}", folder.display()))?;
        let columns = std::fs::read_to_string(dir.join(CSV)).ok().and_then(|t| {
            let head = t.lines().next()?.split(',').skip(2).map(String::from);
            Some(head.collect())
        });
        Ok(PolicyEval {
            command,
            every: every.max(1),
            dir: dir.to_path_buf(),
            columns,
        })
    }

    /// Forgets the snapshots and rows of an earlier run in the same folder (a run from the
    /// start).
    pub fn start_afresh(&mut self) {
        record::clear_snapshots(&self.dir);
        self.columns = None;
    }

    pub fn due(&self, t: u64, total: u64) -> bool {
        t.is_multiple_of(self.every) || t == total
    }

    /// Runs the command on theta_t and appends its row; `wall`: the run's seconds so far.
    pub fn evaluate(
        &mut self,
        setup: &Setup,
        thetas: &Params,
        t: u64,
        wall: f64,
    ) -> Result<(), String> {
        let theta = record::write_snapshot(&self.dir, setup, thetas, t)?;
        self.judge(&theta, t, wall)
    }

    /// The iterations that have a row already.
    pub fn judged(&self) -> Vec<u64> {
        let text = std::fs::read_to_string(self.dir.join(CSV)).unwrap_or_default();
        let first = |l: &str| l.split(',').next()?.parse().ok();
        text.lines().skip(1).filter_map(first).collect()
    }

    /// Runs the command on the snapshot `theta` of iteration t and appends its row.
    pub fn judge(&mut self, theta: &Path, t: u64, wall: f64) -> Result<(), String> {
        let folder = record::snapshots(&self.dir);
        let out = folder.join(format!("eval-{t}.json"));
        let log = folder.join(format!("eval-{t}.log"));
        let file = std::fs::File::create(&log)
            .map_err(|e| format!("cannot write {}: {e}", log.display()))?;
        let err = file.try_clone().map_err(|e| e.to_string())?;
        let status = Command::new("sh")
            .arg("-c")
            .arg(&self.command)
            .env("DSCP_THETA", theta)
            .env("DSCP_ITERATION", t.to_string())
            .env("DSCP_EVAL_OUT", &out)
            .stdout(file)
            .stderr(err)
            .status()
            .map_err(|e| format!("cannot run the policy evaluation `{}`: {e}", self.command))?;
        if !status.success() {
            return Err(format!(
                "the policy evaluation `{}` failed at iteration {t} ({status}); its output: {}",
                self.command,
                log.display()
            ));
        }
        let values = read_answer(&out)?;
        let columns = self
            .columns
            .get_or_insert_with(|| values.iter().map(|(k, _)| k.clone()).collect())
            .clone();
        let path = self.dir.join(CSV);
        let fresh = !path.exists();
        let mut csv = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        let mut text = String::new();
        if fresh {
            text += &format!("iteration,wall_time_s,{}\n", columns.join(","));
        }
        text += &format!("{t},{wall:.3}");
        for c in &columns {
            let v = values
                .iter()
                .find(|(k, _)| k == c)
                .map_or(f64::NAN, |(_, v)| *v);
            text += &format!(",{v}");
        }
        text.push('\n');
        csv.write_all(text.as_bytes())
            .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        let summary: Vec<String> = values
            .iter()
            .map(|(k, v)| format!("{k} = {v:.4}"))
            .collect();
        tracing::info!("iteration {t}: policy evaluation: {}", summary.join(", "));
        Ok(())
    }

    /// policy_eval_<column>.svg against the iteration, from the rows of policy_eval.csv.
    pub fn plot(&self, name: &str) -> Result<(), String> {
        let path = self.dir.join(CSV);
        let Ok(text) = std::fs::read_to_string(&path) else {
            return Ok(());
        };
        let mut lines = text.lines();
        let head: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
        let rows: Vec<Vec<f64>> = lines
            .map(|l| {
                l.split(',')
                    .map(|v| v.parse().unwrap_or(f64::NAN))
                    .collect()
            })
            .collect();
        for (c, column) in head.iter().enumerate().skip(2) {
            line_chart(
                &self.dir.join(format!("policy_eval_{column}.svg")),
                &Chart {
                    title: &format!("{name}: {column} of the policy (--policy-eval)"),
                    x_label: "iteration t",
                    y_label: column,
                    log_y: false,
                    references: vec![],
                    changes: vec![],
                },
                &[Series {
                    name: "DSCP".into(),
                    points: rows
                        .iter()
                        .map(|r| (r[0], r.get(c).copied().unwrap_or(f64::NAN)))
                        .collect(),
                    band: None,
                }],
            )?;
        }
        Ok(())
    }
}

/// The numbers of an answer: an object's numeric fields, or their means over a list of
/// objects, in the order of the first object.
fn read_answer(path: &Path) -> Result<Vec<(String, f64)>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("the policy evaluation wrote no {} ({e})", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", path.display()))?;
    let items = match v {
        serde_json::Value::Array(a) => a,
        o => vec![o],
    };
    let mut keys: Vec<String> = Vec::new();
    for item in &items {
        let obj = item.as_object().ok_or_else(|| {
            format!(
                "{}: expected an object of numbers or a list of them",
                path.display()
            )
        })?;
        for (k, x) in obj {
            // A seed names an evaluation, it does not measure one.
            if x.is_number() && k != "seed" && !keys.contains(k) && !k.contains(',') {
                keys.push(k.clone());
            }
        }
    }
    if keys.is_empty() {
        return Err(format!("{}: no numbers in the answer", path.display()));
    }
    Ok(keys
        .into_iter()
        .map(|k| {
            let xs: Vec<f64> = items.iter().filter_map(|i| i.get(&k)?.as_f64()).collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            (k, mean)
        })
        .collect())
}

/// `dscp policy-eval RUN`: the snapshots of theta in a run folder that policy_eval.csv lacks,
/// judged with the policy evaluation of `dscp run`.
#[derive(clap::Args)]
pub struct JudgeArgs {
    /// The run folder (a deployed run's with `env-server --theta-snapshots`, or `dscp run`'s).
    run_dir: PathBuf,
    /// The command (as `dscp run --policy-eval`). Default: the scenario's own (a SUMO
    /// scenario: the delay on the whole demand), found from the run's config.json.
    #[arg(long)]
    command: Option<String>,
    /// Judge only the snapshots at multiples of this (and at 0 and the last iteration).
    #[arg(long, default_value_t = 1)]
    every: u64,
}

pub fn judge_run(a: &JudgeArgs) -> Result<(), String> {
    let dir = &a.run_dir;
    let config_path = dir.join("config.json");
    let config: serde_json::Value = std::fs::read_to_string(&config_path)
        .map_err(|e| format!("cannot read {}: {e}", config_path.display()))
        .and_then(|t| {
            serde_json::from_str(&t)
                .map_err(|e| format!("{}: not JSON: {e}", config_path.display()))
        })?;
    let spec: common::protocol::scenario::ScenarioSpec =
        serde_json::from_value(config["scenario"].clone())
            .map_err(|e| format!("{}: field `scenario`: {e}", config_path.display()))?;
    let total = spec.iterations;
    let name = spec.name.clone();
    let command = match &a.command {
        Some(c) => c.clone(),
        None => {
            let file = config["scenario_file"].as_str().ok_or_else(|| {
                format!(
                    "{}: no field `scenario_file`: give --command",
                    config_path.display()
                )
            })?;
            let setup = spec
                .build_with(common::protocol::scenario::no_custom_env)
                .map_err(|e| format!("{}: field `scenario`: {e}", config_path.display()))?;
            crate::remote_model::default_policy_eval(&setup, Path::new(file)).ok_or_else(|| {
                format!("scenario {file} names no policy evaluation of its own: give --command")
            })?
        }
    };
    let snapshots = record::snapshot_iterations(dir);
    if snapshots.is_empty() {
        return Err(format!(
            "{}: no snapshots of theta (run the env-server with --theta-snapshots)",
            record::snapshots(dir).display()
        ));
    }
    // metrics.csv's wall_time_s (column 4) at each row (none if it cannot be read).
    let walls = crate::run::read_metrics(&dir.join("metrics.csv")).unwrap_or_default();
    let mut pe = PolicyEval::new(command, a.every, dir)?;
    let done = pe.judged();
    let todo: Vec<u64> = snapshots
        .into_iter()
        .filter(|&t| !done.contains(&t) && (t == 0 || pe.due(t, total)))
        .collect();
    for &t in &todo {
        let wall = walls
            .iter()
            .find(|r| r[0] as u64 == t)
            .map_or(f64::NAN, |r| r[4]);
        pe.judge(&record::snapshot(dir, t), t, wall)?;
    }
    pe.plot(&name)?;
    println!(
        "policy-eval: {} snapshots judged, {} judged before; rows in {}",
        todo.len(),
        done.len(),
        dir.join(CSV).display()
    );
    Ok(())
}
