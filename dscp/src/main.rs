//! `dscp`: the in-process runner of Algorithm 1, the exact evaluator, benchmarks and plots.

mod alloc_count;
mod bench;
mod bias;
mod experiment;
mod fuzz;
mod plot;
mod policy_eval;
mod remote_model;
mod run;
mod scale;
mod variance;

use clap::{Args, Parser, Subcommand};
use common::model::params::Params;
use std::path::PathBuf;
use std::process::ExitCode;

#[global_allocator]
static ALLOCATOR: alloc_count::Counting = alloc_count::Counting;

#[derive(Parser)]
#[command(
    name = "dscp",
    version,
    about = "Distributed Scalable Coupled Policy (DSCP): in-process runner, exact evaluator, benchmarks"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run Algorithm 1 in one process (N agent cores + the environment over a simulated network).
    Run(RunArgs),
    /// Print the exact J(theta) and ||grad J(theta)|| of a scenario at theta = 0 or at a saved theta.
    Eval {
        scenario: PathBuf,
        /// A final_theta.json of a run; theta = 0 when absent.
        #[arg(long)]
        theta: Option<PathBuf>,
        /// The scenario overrides of the run (`--features`, `--kappa-p`, ...).
        #[command(flatten)]
        overrides: Overrides,
    },
    /// Print throughput and memory figures of the in-process runner.
    Bench(bench::BenchArgs),
    /// Print how the in-process runner scales with N (global and localized push-sum).
    Scale(scale::ScaleArgs),
    /// Run the paper's experiments over several seeds (comparison: Fig. 2, 3; ablation: Fig. 4).
    Experiment(experiment::ExperimentArgs),
    /// Measure the variance of eq. (18) at a fixed theta, per estimator (variance reduction).
    Variance(variance::VarianceArgs),
    /// The bias-variance table of the critic's lambda-returns against the exact grad J.
    Bias(bias::BiasArgs),
    /// Redraw the plots of a run folder from its metrics.csv.
    Plot { run_dir: PathBuf },
    /// Judge a run folder's snapshots of theta (`env-server --theta-snapshots`) that
    /// policy_eval.csv lacks, as `dscp run --policy-eval` does in process.
    PolicyEval(policy_eval::JudgeArgs),
    /// Fuzzing at scale: mutated inputs of every key kind into the cores (`cores`) or into a
    /// running deployment (`wire`); `launch/fuzz.sh` runs both.
    Fuzz(fuzz::FuzzArgs),
    /// The optimum J* of the policy class: exact gradient ascent (Armijo steps) from theta = 0
    /// until ||grad J|| < --tol; prints J(0), J*, the steps it took, and writes theta*.
    Optimum {
        #[arg(default_value = "scenarios/paper-path-planning.json")]
        scenario: PathBuf,
        #[arg(long, default_value_t = 1e-4)]
        tol: f64,
        /// The largest step eta (the line search grows it up to this).
        #[arg(long, default_value_t = 16.0)]
        max_step: f64,
        /// Give up after this many exact evaluations (each with the gradient).
        #[arg(long, default_value_t = 200_000)]
        max_evaluations: u64,
        /// Where to write theta* (final_theta.json format).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Start the ascent at this theta (a run's final_theta.json) instead of 0: tells a
        /// run that stopped short at a local optimum from one on a slow plateau.
        #[arg(long)]
        from: Option<PathBuf>,
        /// Scenario overrides (`--features` for J* of a feature class, `--kappa-p`, ...).
        #[command(flatten)]
        overrides: Overrides,
    },
    /// Print the number of agents N of a scenario (its graph only; any environment kind).
    Agents { scenario: PathBuf },
    /// Place the agents of a scenario on H hosts (`agent --ids`): one line per host, its
    /// name and its ids (`h0 0-24`), regions of the graph grown breadth-first so that most
    /// edges stay inside a host; the number of edges between hosts on standard error.
    Hosts {
        scenario: PathBuf,
        #[arg(long)]
        hosts: usize,
    },
    /// Write a scenario with its environment as `"kind": "tabular"` tables (the same MDP):
    /// a template for your own problem, and the check of the tabular kind.
    Tabular {
        scenario: PathBuf,
        /// Output scenario file (default: standard output).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Args)]
struct RunArgs {
    /// Scenario file (JSON).
    #[arg(default_value = "scenarios/paper-path-planning.json")]
    scenario: PathBuf,
    #[command(flatten)]
    overrides: Overrides,
    /// Run folder (default results/<scenario>-kp<kappa_p>-seed<seed>-inprocess).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Evaluate J, ||grad J|| and the estimation error every this many iterations.
    #[arg(long, default_value_t = 100)]
    eval_every: u64,
    /// Encode every message to JSON and back, as the network does.
    #[arg(long)]
    json_transport: bool,
    /// Continue the run in --out (or the default folder) from its checkpoint.json.
    #[arg(long)]
    resume: bool,
    /// Replay a recorded membership log (a run folder's membership.jsonl: one epoch per line)
    /// instead of the scenario's own `membership` schedule.
    #[arg(long)]
    membership: Option<PathBuf>,
    /// A served scenario's model command (run by `sh -c` with DSCP_CONNECT, DSCP_RUN and
    /// DSCP_PREFIX set; its output in <run folder>/model.log). Default: the scenario's own
    /// (tools/sumo_model.py's scenarios), else none: start the model yourself.
    #[arg(long)]
    model: Option<String>,
    /// Where this process listens for the served model (a Zenoh endpoint).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    model_listen: String,
    /// Seconds one question to the model may take before it is asked again.
    #[arg(long, default_value_t = 10.0)]
    model_timeout: f64,
    /// Seconds to wait for the model's first answer (it may build its state first).
    #[arg(long, default_value_t = 300.0)]
    model_hello_within: f64,
    /// Judge the policy with this command every --policy-eval-every iterations, at 0 and at
    /// the end (run by `sh -c` with DSCP_THETA, DSCP_ITERATION, DSCP_EVAL_OUT; it writes a JSON
    /// object of numbers there): policy_eval.csv and a plot per number. Default: the
    /// scenario's own (a SUMO scenario: the delay on the whole demand), else none; `none`
    /// turns it off.
    #[arg(long)]
    policy_eval: Option<String>,
    /// Iterations between two policy evaluations (default: --eval-every).
    #[arg(long)]
    policy_eval_every: Option<u64>,
}

use common::run::cli::{load_spec, Overrides};

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_target(false)
        .init();
    match dispatch(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn dispatch(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Run(a) => {
            let spec = load_spec(&a.scenario, &a.overrides)?;
            let setup = std::sync::Arc::new(
                spec.build_with(common::protocol::scenario::no_custom_env)
                    .map_err(|e| format!("scenario {}: {e}", a.scenario.display()))?,
            );
            let model = setup.env.served().map(|_| remote_model::ModelOptions {
                listen: a.model_listen.clone(),
                command: a
                    .model
                    .clone()
                    .or_else(|| remote_model::default_command(&setup, &a.scenario)),
                timeout: a.model_timeout,
                hello_within: a.model_hello_within,
            });
            let policy_eval = match a.policy_eval.as_deref() {
                Some("none") => None,
                Some(cmd) => Some(cmd.to_string()),
                None => remote_model::default_policy_eval(&setup, &a.scenario),
            }
            .map(|cmd| (cmd, a.policy_eval_every.unwrap_or(a.eval_every)));
            let opts = run::RunOptions {
                policy_eval,
                model,
                scenario: a.scenario,
                out: a.out,
                eval_every: a.eval_every,
                json_transport: a.json_transport,
                resume: a.resume,
                membership: a.membership,
            };
            let s = run::run(spec, setup, &opts)?;
            let j = if s.final_j.is_nan() {
                // A served model: no exact J, the sampled returns of the last window.
                format!(
                    "J not evaluated exactly (a served model); J_mc = {:.4} +- {:.4}",
                    s.final_j_mc.0, s.final_j_mc.1
                )
            } else {
                format!(
                    "J: {:.6} -> {:.6}; ||grad J|| = {:.4e}",
                    s.initial_j, s.final_j, s.final_grad_norm
                )
            };
            println!(
                "{}: {} iterations in {:.2} s ({:.0} it/s); {j}; estimation error = {:.3e}; results in {}",
                s.scenario, s.iterations, s.wall_time_s, s.iterations_per_s, s.final_estimation_error, s.run_dir
            );
            Ok(())
        }
        Command::Eval {
            scenario,
            theta,
            overrides,
        } => {
            let spec = load_spec(&scenario, &overrides)?;
            let setup = spec.build().map_err(|e| e.to_string())?;
            let th = match theta {
                None => Params::zeros(setup.n(), setup.dim()),
                Some(p) => read_theta(&p, &setup)?,
            };
            let ex = common::learn::exact::Exact::new(setup.problem());
            let ev = ex.evaluate(&th, true);
            println!(
                "{}: J(theta) = {:.12}, ||grad J(theta)|| = {:.6e} (N = {}, d = {}, horizon H = {})",
                setup.spec.name,
                ev.objective,
                ev.gradient.expect("asked for").norm(),
                setup.n(),
                setup.dim(),
                ex.horizon()
            );
            Ok(())
        }
        Command::Bench(a) => bench::bench(&a),
        Command::Scale(a) => scale::scale(&a),
        Command::Variance(a) => variance::variance(&a),
        Command::Bias(a) => bias::bias(&a),
        Command::Fuzz(a) => fuzz::fuzz(a),
        Command::Experiment(a) => experiment::experiment(&a),
        Command::Optimum {
            scenario,
            tol,
            max_step,
            max_evaluations,
            out,
            from,
            overrides,
        } => {
            let spec = load_spec(&scenario, &overrides)?;
            let setup = spec
                .build()
                .map_err(|e| format!("scenario {}: {e}", scenario.display()))?;
            let j0 = common::learn::exact::objective(
                setup.problem(),
                &Params::zeros(setup.n(), setup.dim()),
            );
            let start = match &from {
                None => Params::zeros(setup.n(), setup.dim()),
                Some(p) => {
                    let th = read_theta(p, &setup)?;
                    eprintln!(
                        "optimum: from {}: J = {:.9}",
                        p.display(),
                        common::learn::exact::objective(setup.problem(), &th)
                    );
                    th
                }
            };
            let started = std::time::Instant::now();
            let mut next_line = 1u64;
            let found = common::run::baselines::ascend_to_stationary(
                &setup,
                start,
                tol,
                max_step,
                max_evaluations,
                |k, j, g, eta| {
                    if k >= next_line {
                        eprintln!(
                            "optimum: step {k}: J = {j:.9}, ||grad J|| = {g:.3e}, eta = {eta:.3e}"
                        );
                        next_line *= 2;
                    }
                },
            );
            println!(
                "{}: J(0) = {j0:.9}, J* = {:.9}, ||grad J|| = {:.3e} ({}), {} steps, {} exact evaluations, {:.1} s",
                setup.spec.name,
                found.objective,
                found.grad_norm,
                if found.converged { format!("below {tol:e}") } else { "evaluation budget spent".to_string() },
                found.steps,
                found.evaluations,
                started.elapsed().as_secs_f64()
            );
            if let Some(path) = out {
                common::run::record::write_json(
                    &path,
                    &common::run::record::theta_record(&setup, &found.theta, found.steps),
                )?;
            }
            Ok(())
        }
        Command::Agents { scenario } => {
            let spec = load_spec(&scenario, &Overrides::default())?;
            // Every id that is ever a member (agents that join later included).
            let m = spec
                .membership()
                .map_err(|e| format!("scenario {}: {e}", scenario.display()))?;
            println!("{}", m.universe());
            Ok(())
        }
        Command::Hosts { scenario, hosts } => {
            let spec = load_spec(&scenario, &Overrides::default())?;
            let graph = spec
                .build_graph()
                .map_err(|e| format!("scenario {}: {e}", scenario.display()))?;
            let parts = common::model::placement::bfs_parts(&graph, hosts)?;
            for p in &parts {
                println!("h{} {}", p[0], common::model::placement::format_ids(p));
            }
            eprintln!(
                "dscp hosts: {} agents on {hosts} hosts, {} of {} edges between hosts",
                graph.n(),
                common::model::placement::cut_edges(&graph, &parts),
                graph.edges().len()
            );
            Ok(())
        }
        Command::Tabular { scenario, out } => {
            let mut spec = load_spec(&scenario, &Overrides::default())?;
            let setup = spec.build().map_err(|e| e.to_string())?;
            let tables = common::model::env::tabular::to_spec(setup.env.as_ref())
                .map_err(|e| format!("scenario {}: {e}", scenario.display()))?;
            spec.environment = common::protocol::scenario::EnvSpec::Tabular(tables);
            spec.name = format!("{}-tabular", spec.name);
            spec.description = format!(
                "{} Written as tabular tables by `dscp tabular {}`.",
                spec.description,
                scenario.display()
            );
            let text = spec.to_json_pretty() + "\n";
            match out {
                Some(path) => std::fs::write(&path, text)
                    .map_err(|e| format!("cannot write {}: {e}", path.display())),
                None => {
                    print!("{text}");
                    Ok(())
                }
            }
        }
        Command::PolicyEval(a) => policy_eval::judge_run(&a),
        Command::Plot { run_dir } => {
            let rows = run::read_metrics(&run_dir.join("metrics.csv"))?;
            let name = run_dir
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            run::plot_rows(&run_dir, &rows, &name)
        }
    }
}

/// Reads the `theta` rows of a final_theta.json, checked against the scenario.
fn read_theta(
    path: &std::path::Path,
    setup: &common::protocol::scenario::Setup,
) -> Result<Params, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let rows: Vec<Vec<f64>> = serde_json::from_value(v.get("theta").cloned().unwrap_or_default())
        .map_err(|e| format!("{}: field `theta`: {e}", path.display()))?;
    if rows.len() != setup.n() || rows.iter().any(|r| r.len() != setup.dim()) {
        return Err(format!(
            "{}: field `theta`: expected {} rows of {} values",
            path.display(),
            setup.n(),
            setup.dim()
        ));
    }
    Ok(Params::from_rows(&rows))
}
