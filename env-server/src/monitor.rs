//! The opt-in evaluation telemetry of a networked run: collects every agent's `Monitor`
//! report for an iteration, evaluates exactly (J, ||grad J||, estimation error) and writes the
//! same run folder as the in-process runner (metrics.csv, final_theta.json, summary.json,
//! config.json); `dscp plot <folder>` draws the curves.

use common::learn::exact::Exact;
use common::model::params::{HeldRows, Params};
use common::protocol::epochs::EpochSetups;
use common::protocol::scenario::Setup;
use common::protocol::wire::{self, Status};
use common::run::metrics::{csv_row, estimation_error, ReturnWindow, Row, METRICS_HEADER};
use common::run::record::{self, write_json};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Without telemetry, the Monte Carlo J of every this many iterations goes to metrics.csv.
pub const MC_EVERY: u64 = 100;

pub struct Monitor<'a> {
    setup: &'a Setup,
    /// The setups of the membership epochs (one without changes): reports, J and the
    /// estimation error of iteration t are those of the epoch t ran under.
    epochs: &'a EpochSetups,
    /// Per epoch (None: a served model, which has no exact evaluation).
    exact: Vec<Option<Exact<'a>>>,
    dir: PathBuf,
    every: u64,
    total: u64,
    csv: Option<std::io::BufWriter<std::fs::File>>,
    pending: BTreeMap<u64, BTreeMap<usize, wire::Monitor>>,
    rows: Vec<Row>,
    returns: ReturnWindow,
    /// Monitor points whose row cannot be made (an agent removed before its report came).
    given_up: Vec<u64>,
    /// `--theta-snapshots`: theta of every monitor point into `<out>/policy_eval/`.
    snapshots: bool,
}

/// What a restarted env-server needs to continue the telemetry (part of its checkpoint).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MonitorState {
    pub pending: BTreeMap<u64, BTreeMap<usize, wire::Monitor>>,
    #[serde(with = "common::run::metrics::rows_serde")]
    pub rows: Vec<Row>,
    /// The episode returns not yet in a row (Monte Carlo J).
    #[serde(default)]
    pub returns: ReturnWindow,
    /// The monitor points given up at a decision (a restart must not wait for them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub given_up: Vec<u64>,
}

impl<'a> Monitor<'a> {
    pub fn new(
        epochs: &'a EpochSetups,
        dir: &Path,
        every: u64,
        args: &crate::Args,
        total: u64,
        restored: Option<MonitorState>,
    ) -> Result<Monitor<'a>, String> {
        let setup: &'a Setup = epochs.at(0);
        if args.theta_snapshots && every == 0 {
            return Err("--theta-snapshots needs telemetry (--monitor-every K > 0): the snapshots are theta at the monitor points".into());
        }
        let config = serde_json::json!({
            "scenario": setup.spec,
            "scenario_file": args.common.scenario,
            "scenario_hash": setup.hash,
            "runner": {
                "kind": "distributed",
                "run": args.common.net.run,
                "prefix": args.common.net.prefix,
                "monitor_every": every,
                "listen": args.common.net.listen,
                "connect": args.common.net.connect,
                "zenoh_config": args.common.net.config,
            },
            "derived": { "n_agents": setup.n(), "d": setup.dim(), "reward_radius": setup.reward_radius() },
            "schema_version": wire::SCHEMA_VERSION,
        });
        write_json(&dir.join("config.json"), &config)?;
        let mut m = Monitor {
            setup,
            epochs,
            exact: Vec::new(),
            dir: dir.to_path_buf(),
            every,
            total,
            csv: None,
            pending: BTreeMap::new(),
            rows: Vec::new(),
            returns: ReturnWindow::default(),
            given_up: Vec::new(),
            snapshots: args.theta_snapshots,
        };
        {
            // Without telemetry metrics.csv still gets the Monte Carlo J of the env-server's
            // own episodes (`MC_EVERY`): it reveals no parameter.
            let path = dir.join("metrics.csv");
            let mut csv = std::io::BufWriter::new(
                std::fs::File::create(&path)
                    .map_err(|e| format!("cannot write {}: {e}", path.display()))?,
            );
            writeln!(csv, "{METRICS_HEADER}").map_err(|e| e.to_string())?;
            // A served model has no exact evaluation: J and grad_norm are NaN, J_mc remains.
            let exact: Vec<Option<Exact>> = epochs
                .all()
                .iter()
                .map(|s| (every > 0 && s.env.served().is_none()).then(|| Exact::new(s.problem())))
                .collect();
            match restored {
                // After a restart: the rows so far are written again, the partial reports kept.
                Some(st) if !st.rows.is_empty() => {
                    m.rows = st.rows;
                    m.pending = st.pending;
                    m.returns = st.returns;
                    m.given_up = st.given_up;
                }
                _ if every == 0 => {}
                _ => {
                    let (j, g) = match &exact[0] {
                        Some(ex) => {
                            let ev = ex.evaluate(&setup.initial_params(), true);
                            (ev.objective, ev.gradient.expect("asked for").norm())
                        }
                        None => (f64::NAN, f64::NAN),
                    };
                    m.rows.push([
                        0.0,
                        j,
                        g,
                        0.0,
                        0.0,
                        0.0,
                        f64::NAN,
                        f64::NAN,
                        1.0,
                        setup.n_members() as f64,
                    ]);
                    if m.snapshots {
                        record::clear_snapshots(dir);
                        record::write_snapshot(dir, setup, &setup.initial_params(), 0)?;
                    }
                }
            }
            for row in &m.rows {
                writeln!(csv, "{}", csv_row(row)).map_err(|e| e.to_string())?;
            }
            csv.flush().map_err(|e| e.to_string())?;
            m.exact = exact;
            m.csv = Some(csv);
        }
        Ok(m)
    }

    /// After a membership decision: the epochs with the decision applied, and everything of
    /// iterations `b` and later dropped (they are redone); a row before `b` still waiting for
    /// the report of an agent removed (`gone`) is given up (it cannot come), and said so.
    /// metrics.csv is written again from the rows kept.
    pub fn rollback(
        &mut self,
        epochs: &'a EpochSetups,
        b: u64,
        gone: &[usize],
    ) -> Result<(), String> {
        self.epochs = epochs;
        self.setup = epochs.at(0);
        self.exact = epochs
            .all()
            .iter()
            .map(|s| (self.every > 0 && s.env.served().is_none()).then(|| Exact::new(s.problem())))
            .collect();
        let dropped: Vec<u64> = self
            .rows
            .iter()
            .map(|r| r[0] as u64)
            .filter(|&t| t >= b && t > 0)
            .collect();
        for &t in &dropped {
            if !self.returns.untake(t) {
                return Err(format!(
                    "the metrics row of iteration {t} is redone, but its episode returns are gone"
                ));
            }
        }
        self.rows.retain(|r| (r[0] as u64) < b || r[0] == 0.0);
        if self.snapshots {
            // Redone: theta there is written again when its row is, if it is.
            for &t in &dropped {
                let _ = std::fs::remove_file(record::snapshot(&self.dir, t));
            }
        }
        self.returns.truncate(b);
        self.pending.retain(|&t, _| t < b);
        let lost: Vec<u64> = self
            .pending
            .iter()
            .filter(|(_, got)| gone.iter().any(|i| !got.contains_key(i)))
            .map(|(&t, _)| t)
            .collect();
        for t in lost {
            self.pending.remove(&t);
            self.given_up.push(t);
            tracing::warn!("env-server: the metrics row of iteration {t} is left out: agents {gone:?} were removed before their report of it came");
        }
        let mut text = format!("{METRICS_HEADER}\n");
        for row in &self.rows {
            text += &csv_row(row);
            text.push('\n');
        }
        let path = self.dir.join("metrics.csv");
        std::fs::write(&path, text).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        self.csv = Some(std::io::BufWriter::new(
            std::fs::OpenOptions::new()
                .append(true)
                .open(&path)
                .map_err(|e| format!("cannot write {}: {e}", path.display()))?,
        ));
        Ok(())
    }

    pub fn state(&self) -> MonitorState {
        MonitorState {
            pending: self.pending.clone(),
            rows: self.rows.clone(),
            returns: self.returns.clone(),
            given_up: self.given_up.clone(),
        }
    }

    /// Files iteration t's episode return G_t for the Monte Carlo J of its row.
    pub fn add_return(&mut self, t: u64, g: f64) {
        self.returns.push(t, g);
    }

    /// Without telemetry: after episode t, a row of the Monte Carlo J of the episodes since
    /// the last one, every `MC_EVERY` iterations and at the end (J, gradient and estimation
    /// errors are not evaluated: NaN).
    pub fn episode_done(&mut self, t: u64, wall: f64) -> Result<(), String> {
        if self.every > 0 || (!t.is_multiple_of(MC_EVERY) && t != self.total) {
            return Ok(());
        }
        if self.rows.iter().any(|r| r[0] as u64 == t) {
            return Ok(()); // a replayed episode after a restart
        }
        let (j_mc, se) = self
            .returns
            .take(common::run::metrics::previous_point(t, MC_EVERY), t);
        let epoch = self.epochs.at(t);
        let nan = f64::NAN;
        let row = [
            t as f64,
            nan,
            nan,
            nan,
            wall,
            nan,
            j_mc,
            se,
            epoch.first as f64,
            epoch.n_members() as f64,
        ];
        let csv = self.csv.as_mut().expect("metrics.csv is open");
        writeln!(csv, "{}", csv_row(&row)).map_err(|e| e.to_string())?;
        csv.flush().map_err(|e| e.to_string())?;
        self.rows.push(row);
        Ok(())
    }

    /// The earliest monitor point up to `completed` whose row is missing (to ask again).
    pub fn first_missing(&self, completed: u64) -> Option<u64> {
        if self.every == 0 {
            return None;
        }
        let done: std::collections::BTreeSet<u64> = self.rows.iter().map(|r| r[0] as u64).collect();
        (1..=completed.min(self.total))
            .filter(|t| t % self.every == 0 || *t == self.total)
            .find(|t| !done.contains(t) && !self.given_up.contains(t))
    }

    /// Files agent `from`'s report; evaluates the iteration once all agents' are in.
    /// Ok(false): a copy of a report already filed (ignored).
    pub fn add(&mut self, from: usize, r: wire::Monitor, wall: f64) -> Result<bool, String> {
        let epoch = self.epochs.index_at(r.iteration);
        let setup: &Setup = &self.epochs.all()[epoch];
        let (n, d) = (setup.n_members(), setup.dim());
        if !setup.is_member(from) {
            return Err(format!(
                "monitor report of agent {from} for iteration {}, when it is not a member",
                r.iteration
            ));
        }
        if self.every == 0 {
            return Err(format!(
                "monitor report from agent {from}, but telemetry is off"
            ));
        }
        if r.iteration == 0
            || r.iteration > self.total
            || (!r.iteration.is_multiple_of(self.every) && r.iteration != self.total)
        {
            return Err(format!(
                "monitor report of agent {from} for iteration {}, which is not a monitor point",
                r.iteration
            ));
        }
        let held = setup.estimated_ids(from);
        if r.theta_before.len() != d
            || r.theta_after.len() != d
            || r.estimates.len() != held.len() * d
        {
            return Err(format!(
                "monitor report of agent {from}: wrong vector lengths"
            ));
        }
        let t = r.iteration;
        if self.rows.iter().any(|row| row[0] as u64 == t) || self.given_up.contains(&t) {
            return Ok(false);
        }
        let slot = self.pending.entry(t).or_default();
        match slot.get(&from) {
            Some(old) if *old == r => return Ok(false),
            Some(_) => {
                return Err(format!(
                    "monitor report of agent {from} for iteration {t} differs from the one filed"
                ))
            }
            None => {
                slot.insert(from, r);
            }
        }
        if slot.len() == n {
            let reports = self.pending.remove(&t).expect("present");
            // Row i = theta_i; ids that are not members of the epoch are zeros (nothing
            // reads them).
            let dense = |f: &dyn Fn(&wire::Monitor) -> &Vec<f64>| {
                let mut p = Params::zeros(setup.n(), d);
                for (&i, r) in &reports {
                    p.row_mut(i).copy_from_slice(f(r));
                }
                p
            };
            let before = dense(&|r| &r.theta_before);
            let after = dense(&|r| &r.theta_after);
            let estimates: Vec<(usize, HeldRows)> = reports
                .iter()
                .map(|(&i, r)| {
                    let rows = r
                        .estimates
                        .chunks(d)
                        .map(|c| c.to_vec())
                        .collect::<Vec<_>>();
                    let ids = setup.estimated_ids(i).into();
                    (i, HeldRows::from_table(ids, Params::from_rows(&rows)))
                })
                .collect();
            let (j, g) = match &self.exact[epoch] {
                Some(ex) => {
                    let ev = ex.evaluate(&after, true);
                    (ev.objective, ev.gradient.expect("asked for").norm())
                }
                None => (f64::NAN, f64::NAN),
            };
            let err = estimation_error(setup, estimates.iter().map(|(i, e)| (*i, e)), &before);
            // A row's reports come after its episode, so its iterations are all in.
            let prev = common::run::metrics::previous_point(t, self.every);
            let (j_mc, se) = self.returns.take(prev, t);
            let row = [
                t as f64,
                j,
                g,
                err.held,
                wall,
                err.used,
                j_mc,
                se,
                setup.first as f64,
                n as f64,
            ];
            let csv = self.csv.as_mut().expect("telemetry on");
            writeln!(csv, "{}", csv_row(&row)).map_err(|e| e.to_string())?;
            csv.flush().map_err(|e| e.to_string())?;
            if self.snapshots {
                // Rows of ids that are not members are 0, as in final_theta.json.
                record::write_snapshot(&self.dir, self.setup, &after, t)?;
            }
            self.rows.push(row);
            // With lost messages rows may complete out of order; keep them sorted.
            self.rows.sort_by(|a, b| a[0].total_cmp(&b[0]));
        }
        Ok(true)
    }

    /// At monitor point t: the earliest point without a row from before t - every, if any.
    /// The agents keep their last two reports (t and t - every), so one still missing from
    /// t - every must be asked for now, before they drop it; a silence may come too late.
    pub fn overdue(&self, t: u64) -> Option<u64> {
        if self.every == 0 || !t.is_multiple_of(self.every) || t < 2 * self.every {
            return None;
        }
        self.first_missing(t - self.every)
    }

    /// True once every monitor point up to the end has its row.
    pub fn complete(&self) -> bool {
        self.first_missing(self.total).is_none()
    }

    /// What the end waits for: the earliest monitor point without a row and the agents
    /// whose report of it is missing.
    pub fn waiting_for(&self) -> String {
        let Some(t) = self.first_missing(self.total) else {
            return "monitor reports".to_string();
        };
        let got = self.pending.get(&t);
        let missing: Vec<usize> = self
            .epochs
            .at(t)
            .members
            .iter()
            .copied()
            .filter(|i| !got.is_some_and(|g| g.contains_key(i)))
            .collect();
        format!("the monitor reports of iteration {t} from agents {missing:?}")
    }

    /// A suffix for progress lines: the latest exact J.
    pub fn last_line(&self) -> String {
        match self.rows.last() {
            Some(r) if r[1].is_nan() && !r[6].is_nan() => format!(
                ", J_mc(iterations to {}) = {:.4} +- {:.4}",
                r[0] as u64, r[6], r[7]
            ),
            Some(r) if self.every > 0 && !r[1].is_nan() => {
                format!(", J(theta_{}) = {:.6}", r[0] as u64, r[1])
            }
            _ => String::new(),
        }
    }

    /// Writes final_theta.json and summary.json; returns the summary line.
    pub fn finish(
        &mut self,
        statuses: &BTreeMap<usize, Status>,
        wall: f64,
        dropped: u64,
        duplicates: u64,
        steps: u64,
        given_up: &[usize],
    ) -> Result<String, String> {
        let s = self.setup;
        if let Some(csv) = self.csv.take() {
            // Rewritten in iteration order (lost messages can complete rows out of order).
            drop(csv);
            let mut text = format!("{METRICS_HEADER}\n");
            for row in &self.rows {
                text += &csv_row(row);
                text.push('\n');
            }
            let path = self.dir.join("metrics.csv");
            std::fs::write(&path, text)
                .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        }
        // Row i = theta_i for every id; one that never was a member keeps theta = 0.
        let zeros = vec![0.0; s.dim()];
        let theta: Vec<&[f64]> = (0..s.n())
            .map(|i| {
                statuses
                    .get(&i)
                    .map_or(zeros.as_slice(), |st| st.theta.as_slice())
            })
            .collect();
        let mut final_theta = serde_json::json!({ "scenario_hash": s.hash, "iterations": self.total, "theta": theta });
        if !given_up.is_empty() {
            // Rows that are 0 because the agent's theta was lost (`give_up_statuses`).
            final_theta["final_status_missing"] = serde_json::json!(given_up);
        }
        write_json(&self.dir.join("final_theta.json"), &final_theta)?;
        let last = self.rows.last().copied();
        // J of the final epoch's members.
        let final_j = match self.exact.last().and_then(|e| e.as_ref()) {
            Some(ex) => ex.objective(&Params::from_rows(
                &theta.iter().map(|t| t.to_vec()).collect::<Vec<_>>(),
            )),
            None => f64::NAN,
        };
        let summary = serde_json::json!({
            "scenario": s.spec.name,
            "scenario_hash": s.hash,
            "runner": "distributed",
            "monitor_every": self.every,
            "iterations": self.total,
            "initial_j": self.rows.first().map(|r| r[1]),
            "final_j": if final_j.is_nan() { None } else { Some(final_j) },
            "final_j_mc": last.map(|r| r[6]).filter(|x| !x.is_nan()),
            "final_j_mc_se": last.map(|r| r[7]).filter(|x| !x.is_nan()),
            "final_grad_norm": last.map(|r| r[2]),
            "final_estimation_error": last.map(|r| r[3]),
            "final_estimation_error_used": last.map(|r| r[5]),
            "wall_time_s": wall,
            "iterations_per_s": self.total as f64 / wall,
            "dropped": dropped,
            "duplicates": duplicates,
            "lockstep_steps": steps,
            "mean_steps_per_iteration": steps as f64 / self.total as f64,
            "neighbour_rounds_per_iteration": 2 + s.reward_radius(),
            "agent_peak_rss_mib": {
                "max": statuses.values().filter_map(|st| st.peak_rss_mib).fold(f64::NAN, f64::max),
                "mean": statuses.values().filter_map(|st| st.peak_rss_mib).sum::<f64>() / statuses.len().max(1) as f64,
            },
            "env_server_peak_rss_mib": common::run::metrics::peak_rss_mib(),
            "final_members": self.epochs.at(self.total).n_members(),
            "final_status_missing": given_up,
            "run_dir": self.dir.display().to_string(),
        });
        write_json(&self.dir.join("summary.json"), &summary)?;
        Ok(format!(
            "env-server: {}: {} iterations in {wall:.2} s ({:.1} it/s); final J = {}; {dropped} inputs rejected, {duplicates} copies ignored; results in {}",
            s.spec.name,
            self.total,
            self.total as f64 / wall,
            match (final_j.is_nan(), last) {
                (false, _) => format!("{final_j:.6}"),
                (true, Some(r)) if !r[6].is_nan() => format!(
                    "not evaluated exactly ({}); Monte Carlo J of iterations {}..{} = {:.4} +- {:.4}",
                    if self.every == 0 { "--monitor-every 0" } else { "a served model" },
                    common::run::metrics::previous_point(r[0] as u64, if self.every == 0 { MC_EVERY } else { self.every }) + 1,
                    r[0] as u64,
                    r[6],
                    r[7]
                ),
                (true, _) if self.every == 0 => "not evaluated (--monitor-every 0)".to_string(),
                (true, _) => "not evaluated exactly (a served model)".to_string(),
            },
            self.dir.display()
        ))
    }
}
