//! `dscp bench`: throughput and peak memory of the in-process runner. Each case runs in a
//! child process of its own, so that its peak RSS (VmHWM) is its own.

use clap::Args;
use common::learn::exact::Exact;
use common::protocol::scenario::ScenarioSpec;
use common::run::sim::InProcess;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

mod shape;

#[derive(Args)]
pub struct BenchArgs {
    /// Run one case in this process and print its figures as JSON (used by the parent).
    #[arg(long)]
    case: Option<String>,
    /// Folder of the scenario files.
    #[arg(long, default_value = "scenarios")]
    scenarios: PathBuf,
    /// Iterations of the paper-scenario cases.
    #[arg(long, default_value_t = 20_000)]
    iterations: u64,
}

struct Case {
    name: &'static str,
    scenario: &'static str,
    iterations: fn(u64) -> u64,
    eval_every: Option<u64>,
    /// The generated grid4x4-shaped problem on the scenario's settings (`shape`): Some(false)
    /// as a table, Some(true) over a dense feature matrix of the same d.
    shape: Option<bool>,
    /// Settings beyond the scenario's (the recommended DSCP, with or without a critic).
    tweak: fn(&mut ScenarioSpec),
}

fn as_is(_: &mut ScenarioSpec) {}

/// The README's recommended DSCP: every step, reward profiles, Adam.
fn recommended(s: &mut ScenarioSpec) {
    s.gradient_estimator = common::learn::estimator::GradientEstimator::EveryStep;
    s.q_baseline = common::learn::q_baseline::QBaseline::RewardProfiles { rate: 0.003 };
    s.optimizer = common::learn::optimizer::Optimizer::adam();
}

/// `recommended` with the critic's lambda-returns (lambda 0.9, rate 0.02).
fn with_critic(s: &mut ScenarioSpec) {
    recommended(s);
    s.critic = Some(common::learn::critic::CriticSpec {
        lambda: 0.9,
        rate: 0.02,
    });
}

const SHAPE_TABLE: &str = "grid 4x4, |S| = 33, |A| = 8, table (d = 264)";
const RECOMMENDED: &str = "paper, every step + reward profiles + Adam";
const CRITIC: &str = "paper, the same with a critic (lambda 0.9)";
const SHAPE_FEATURES: &str = "grid 4x4, F = 33 dense features, |A| = 8 (d = 264)";

const CASES: &[Case] = &[
    Case {
        name: "paper, kappa_p = 2, no evaluation",
        scenario: "paper-path-planning",
        iterations: |n| n,
        eval_every: None,
        shape: None,
        tweak: as_is,
    },
    Case {
        name: "paper, kappa_p = 2, exact evaluation every 100",
        scenario: "paper-path-planning",
        iterations: |n| n,
        eval_every: Some(100),
        shape: None,
        tweak: as_is,
    },
    Case {
        name: "ring N = 100, kappa_p = 2, no evaluation",
        scenario: "ring-100",
        iterations: |_| 500,
        eval_every: None,
        shape: None,
        tweak: as_is,
    },
    Case {
        name: "ring N = 1000, kappa_p = 2, no evaluation",
        scenario: "ring-1000",
        iterations: |_| 10,
        eval_every: None,
        shape: None,
        tweak: as_is,
    },
    Case {
        name: SHAPE_TABLE,
        scenario: "paper-path-planning",
        iterations: |n| n / 4,
        eval_every: None,
        shape: Some(false),
        tweak: as_is,
    },
    Case {
        name: SHAPE_FEATURES,
        scenario: "paper-path-planning",
        iterations: |n| n / 4,
        eval_every: None,
        shape: Some(true),
        tweak: as_is,
    },
    Case {
        name: RECOMMENDED,
        scenario: "paper-path-planning",
        iterations: |n| n / 4,
        eval_every: None,
        shape: None,
        tweak: recommended,
    },
    Case {
        name: CRITIC,
        scenario: "paper-path-planning",
        iterations: |n| n / 4,
        eval_every: None,
        shape: None,
        tweak: with_critic,
    },
];

pub fn bench(a: &BenchArgs) -> Result<(), String> {
    if let Some(case) = &a.case {
        return run_case(a, case);
    }
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    println!(
        "dscp bench: in-process runner (one child process per case; {} cores)",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    println!(
        "{:<52} {:>10} {:>10} {:>12} {:>14} {:>14}",
        "case", "iterations", "wall s", "iter/s", "us/agent-it", "peak RSS MiB"
    );
    let mut per_agent_iteration = std::collections::HashMap::new();
    for c in CASES {
        let iterations = a.iterations.to_string();
        let scenarios = a.scenarios.display().to_string();
        let args = [
            "bench",
            "--case",
            c.name,
            "--iterations",
            &iterations,
            "--scenarios",
            &scenarios,
        ];
        let v = child_case(&exe, c.name, &args)?;
        let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "{:<52} {:>10} {:>10.2} {:>12.0} {:>14.2} {:>14.1}",
            c.name,
            v["iterations"].as_u64().unwrap_or(0),
            f("wall_s"),
            f("iterations_per_s"),
            f("us_per_agent_iteration"),
            f("peak_rss_mib")
        );
        per_agent_iteration.insert(c.name, f("us_per_agent_iteration"));
    }
    let (table, feat) = (
        per_agent_iteration[SHAPE_TABLE],
        per_agent_iteration[SHAPE_FEATURES],
    );
    println!(
        "features against the table of the same d: {feat:.2} against {table:.2} us per \
         agent-iteration, ratio {:.2} (the same problem, push-sum and relay; only the policy \
         differs)",
        feat / table
    );
    println!(
        "the critic's cost: {:.2} against {:.2} us per agent-iteration ({:.2}x)",
        per_agent_iteration[CRITIC],
        per_agent_iteration[RECOMMENDED],
        per_agent_iteration[CRITIC] / per_agent_iteration[RECOMMENDED]
    );
    let mut bytes = Vec::new();
    for tweak in [recommended as fn(&mut ScenarioSpec), with_critic] {
        let mut spec = load(a, "paper-path-planning")?;
        tweak(&mut spec);
        let mut sim = InProcess::new(Arc::new(spec.build().map_err(|e| e.to_string())?));
        sim.set_transport(common::run::sim::Transport::Json);
        sim.run_to(200)?;
        bytes.push(sim.stats().bytes as f64 / 200.0);
    }
    println!(
        "on the wire (JSON, paper scenario, 200 iterations): {:.0} bytes per iteration with the critic against {:.0} without ({:.2}x): its values travel beside the rewards",
        bytes[1],
        bytes[0],
        bytes[1] / bytes[0]
    );
    for scenario in ["paper-path-planning", "power-control"] {
        let spec = load(a, scenario)?;
        let setup = spec.build().map_err(|e| e.to_string())?;
        let ex = Exact::new(setup.problem());
        let theta = common::model::params::Params::zeros(setup.n(), setup.dim());
        let reps = 20;
        let t0 = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(ex.evaluate(&theta, true));
        }
        println!(
            "exact J and grad J, {scenario} (H = {}): {:.2} ms per evaluation",
            ex.horizon(),
            t0.elapsed().as_secs_f64() * 1e3 / reps as f64
        );
    }
    Ok(())
}

/// Runs one case in a child process of this executable (so that its peak RSS is its own) and
/// reads the JSON line it prints.
pub fn child_case(
    exe: &std::path::Path,
    name: &str,
    args: &[&str],
) -> Result<serde_json::Value, String> {
    let out = std::process::Command::new(exe)
        .args(args)
        .output()
        .map_err(|e| format!("cannot start a child for case `{name}`: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "case `{name}` failed: {}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("case `{name}`: {e}"))
}

fn load(a: &BenchArgs, scenario: &str) -> Result<ScenarioSpec, String> {
    ScenarioSpec::from_file(&a.scenarios.join(format!("{scenario}.json")))
        .map_err(|e| e.to_string())
}

fn run_case(a: &BenchArgs, name: &str) -> Result<(), String> {
    let c = CASES
        .iter()
        .find(|c| c.name == name)
        .ok_or_else(|| format!("no bench case `{name}`"))?;
    let mut spec = load(a, c.scenario)?;
    if let Some(features) = c.shape {
        spec = shape::grid4x4_shape(&spec, features)?;
    }
    (c.tweak)(&mut spec);
    spec.iterations = (c.iterations)(a.iterations);
    let setup = Arc::new(spec.build().map_err(|e| e.to_string())?);
    let exact = c.eval_every.map(|_| Exact::new(setup.problem()));
    let mut sim = InProcess::new(setup.clone());
    let t0 = Instant::now();
    for t in 1..=spec.iterations {
        sim.run_iteration()?;
        if let (Some(ex), Some(k)) = (&exact, c.eval_every) {
            if t % k == 0 {
                std::hint::black_box(ex.evaluate(&sim.thetas(), true));
            }
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let v = serde_json::json!({
        "case": name,
        "iterations": spec.iterations,
        "wall_s": wall,
        "iterations_per_s": spec.iterations as f64 / wall,
        "us_per_agent_iteration": wall / (spec.iterations * setup.n() as u64) as f64 * 1e6,
        "peak_rss_mib": common::run::metrics::peak_rss_mib(),
    });
    println!("{v}");
    Ok(())
}
