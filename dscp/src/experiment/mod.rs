//! `dscp experiment comparison|ablation|both|sweep|family|all`: the paper's Section VI over
//! several seeds, in parallel, into one folder: `data.csv` (every evaluation of every run),
//! the figures (mean line, shaded min-max band over seeds) and `report.md` (the claims,
//! measured). `sweep` chooses every method's step sizes, `family` tests claims 4 and 5 on a
//! family of scenarios, and `all` runs everything, the comparison at the sweep's winners.
//! This file runs the jobs; `report.rs` writes the tables and verdicts, `figures.rs` the SVGs.

mod figures;
mod report;

use figures::plots;
use report::{claims, family_report, features_report, main_table, sweep_report, transfer_report};

use common::learn::estimator::GradientEstimator;
use common::learn::exact::Exact;
use common::learn::optimizer::Optimizer;
use common::learn::q_baseline::QBaseline;
use common::learn::schedule::StepSize;
use common::protocol::env_core::episode_stream;
use common::protocol::scenario::{EnvSpec, ScenarioSpec, Setup};
use common::run::baselines::{ascend_to_stationary, dpg, sac, BaselineConfig, ExactAscent};
use common::run::sim::InProcess;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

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

/// A DSCP variant: how the gradient uses the episode, the baseline subtracted from Q-hat and
/// the local update (the paper's: eq. (18), none, eq. (19)).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Variant {
    estimator: GradientEstimator,
    baseline: QBaseline,
    optimizer: Optimizer,
}

const fn variant(
    estimator: GradientEstimator,
    baseline: QBaseline,
    optimizer: Optimizer,
) -> Variant {
    Variant {
        estimator,
        baseline,
        optimizer,
    }
}

const PAPER_ESTIMATOR: GradientEstimator = GradientEstimator::Paper;
const EVERY_STEP: GradientEstimator = GradientEstimator::EveryStep;
const ADAM: Optimizer = Optimizer::Adam {
    beta1: 0.9,
    beta2: 0.999,
    epsilon: 1e-8,
};

/// The paper's DSCP.
const PAPER: Variant = variant(PAPER_ESTIMATOR, QBaseline::None, Optimizer::Sgd);
/// The variance-reduced DSCP of this repository: reward-profile baselines (common/src/learn/q_baseline.rs).
const VR: Variant = variant(
    PAPER_ESTIMATOR,
    QBaseline::RewardProfiles { rate: 0.003 },
    Optimizer::Sgd,
);
/// The every-step estimator with reward-profile baselines (docs/VARIANCE_REDUCTION.md).
const ES_VR: Variant = variant(
    EVERY_STEP,
    QBaseline::RewardProfiles { rate: 0.003 },
    Optimizer::Sgd,
);
/// ES_VR under Adam: the README's recommended DSCP.
const ES_VR_ADAM: Variant = variant(EVERY_STEP, QBaseline::RewardProfiles { rate: 0.003 }, ADAM);

/// Every DSCP variant: the paper's estimator, each baseline of `q_baseline`, and the
/// every-step estimator alone, with reward profiles, and with reward profiles under Adam.
const VARIANTS: [Variant; 8] = [
    PAPER,
    variant(
        PAPER_ESTIMATOR,
        QBaseline::RunningMean { rate: 0.01 },
        Optimizer::Sgd,
    ),
    variant(
        PAPER_ESTIMATOR,
        QBaseline::StateValues { rate: 0.003 },
        Optimizer::Sgd,
    ),
    variant(
        PAPER_ESTIMATOR,
        QBaseline::ActionValues { rate: 0.003 },
        Optimizer::Sgd,
    ),
    VR,
    variant(EVERY_STEP, QBaseline::None, Optimizer::Sgd),
    ES_VR,
    ES_VR_ADAM,
];

/// The label of a DSCP variant: DSCP, then -ES for the every-step estimator, the baseline's
/// suffix and -Adam / -RMSprop for an adaptive step.
fn prefix(v: Variant) -> String {
    let mut s = String::from("DSCP");
    if v.estimator.every_step() {
        s.push_str("-ES");
    }
    s.push_str(match v.baseline {
        QBaseline::None => "",
        QBaseline::RunningMean { .. } => "-RM",
        QBaseline::StateValues { .. } => "-SV",
        QBaseline::ActionValues { .. } => "-AV",
        QBaseline::RewardProfiles { .. } => "-VR",
        QBaseline::LinearValues { .. } => "-LV",
    });
    s.push_str(match v.optimizer {
        Optimizer::Sgd => "",
        Optimizer::Adam { .. } => "-Adam",
        Optimizer::RmsProp { .. } => "-RMSprop",
    });
    s
}

/// The recorded sweep winners of the every-step variants (docs/REPRODUCTION.md).
const RECORDED_ES: StepSize = StepSize::Constant { value: 0.1 };
const RECORDED_ES_VR: StepSize = StepSize::Constant { value: 0.4 };
const RECORDED_ES_VR_ADAM: StepSize = StepSize::Harmonic {
    a: 300.0,
    b: 10000.0,
};

/// The settings each method is run at outside `all`: the winners of the recorded sweep
/// (docs/REPRODUCTION.md, "Step sizes"); `all` uses the winners of its own sweep.
#[derive(Clone, Debug)]
struct Settings {
    /// The step size of each DSCP variant (`VARIANTS`).
    steps: Vec<(Variant, StepSize)>,
    sac: (f64, f64),
    dpg: (f64, f64),
}

impl Settings {
    fn recorded() -> Settings {
        Settings {
            steps: VARIANTS
                .iter()
                .zip([
                    StepSize::Harmonic { a: 50.0, b: 5000.0 },
                    StepSize::Constant { value: 0.01 },
                    StepSize::Constant { value: 0.05 },
                    StepSize::Constant { value: 0.05 },
                    StepSize::Constant { value: 0.08 },
                    RECORDED_ES,
                    RECORDED_ES_VR,
                    RECORDED_ES_VR_ADAM,
                ])
                .map(|(&v, s)| (v, s))
                .collect(),
            sac: (0.3, 1.0),
            dpg: (1.0, 0.1),
        }
    }

    fn step(&self, b: Variant) -> StepSize {
        self.steps
            .iter()
            .find(|x| x.0 == b)
            .map(|x| x.1)
            .expect("every variant has a step size")
    }

    fn set_step(&mut self, b: Variant, step: StepSize) {
        if let Some(x) = self.steps.iter_mut().find(|x| x.0 == b) {
            x.1 = step;
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
enum Method {
    Dscp {
        kappa_p: u32,
        variant: Variant,
        step: StepSize,
    },
    Sac {
        actor: f64,
        critic: f64,
    },
    Dpg {
        actor: f64,
        critic: f64,
    },
}

impl Method {
    fn dscp(kappa_p: u32, variant: Variant, s: &Settings) -> Method {
        Method::Dscp {
            kappa_p,
            variant,
            step: s.step(variant),
        }
    }
    fn paper(kappa_p: u32, s: &Settings) -> Method {
        Method::dscp(kappa_p, PAPER, s)
    }
    fn vr(kappa_p: u32, s: &Settings) -> Method {
        Method::dscp(kappa_p, VR, s)
    }
    /// The method, without its step sizes.
    fn family(&self) -> String {
        match self {
            Method::Dscp {
                kappa_p, variant, ..
            } => format!("{} kappa_p={kappa_p}", prefix(*variant)),
            Method::Sac { .. } => "SAC".into(),
            Method::Dpg { .. } => "DPG".into(),
        }
    }
    /// Its step sizes.
    fn setting(&self) -> String {
        match self {
            Method::Dscp { step, .. } => match step {
                StepSize::Constant { value } => format!("eta {value}"),
                StepSize::Harmonic { a, b } => format!("eta {a}/({b}+t)"),
            },
            Method::Sac { actor, critic } | Method::Dpg { actor, critic } => {
                format!("actor {actor}, critic {critic}")
            }
        }
    }
}

/// One run: a scenario (its seed set), a method, and the part of the report it belongs to.
#[derive(Clone)]
struct Job {
    part: String,
    spec: ScenarioSpec,
    method: Method,
}

/// Rows (iteration, J, ||grad J||, estimation error, environment steps so far) of one run.
type Rows = Vec<[f64; 5]>;

/// Runs with their rows, keyed by (part, method family, setting, seed).
type Results = BTreeMap<(String, String, String, u64), Rows>;

/// Every (method family, setting) of one part of the report, summarised over its seeds.
type Part = BTreeMap<(String, String), Summary>;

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
fn run_all(jobs: Vec<Job>, every: u64, workers: usize) -> Result<Results, String> {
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

/// J(0) and J* of a scenario: the optimum of the DSCP policy class (kappa_p of the scenario).
#[derive(Clone, Copy, Debug)]
struct Optimum {
    j0: f64,
    j_star: f64,
    steps: u64,
    converged: bool,
}

fn optimum(spec: &ScenarioSpec, evaluations: u64) -> Result<Optimum, String> {
    let setup: Setup = spec.build().map_err(|e| e.to_string())?;
    let j0 = common::learn::exact::objective(
        setup.problem(),
        &common::model::params::Params::zeros(setup.n(), setup.dim()),
    );
    // Steps capped at 64: without a cap the line search saturates the softmax on a plateau
    // (docs/REPRODUCTION.md, "The optimum of the policy class").
    let found = ascend_to_stationary(
        &setup,
        common::model::params::Params::zeros(setup.n(), setup.dim()),
        1e-4,
        64.0,
        evaluations,
        |_, _, _, _| {},
    );
    Ok(Optimum {
        j0,
        j_star: found.objective,
        steps: found.steps,
        converged: found.converged,
    })
}

/// The first row at which J - J(0) reaches 95% of `target - J(0)`.
fn first_95(rows: &Rows, target: f64) -> Option<&[f64; 5]> {
    let j0 = rows[0][1];
    if target <= j0 {
        return None;
    }
    rows.iter().find(|r| r[1] - j0 >= 0.95 * (target - j0))
}

/// Iterations to 95% of the run's own final improvement (the paper's "stabilises").
fn t95_final(rows: &Rows) -> f64 {
    first_95(rows, rows[rows.len() - 1][1]).map_or(f64::NAN, |r| r[0])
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

/// What the report says of one (part, family, setting) over its seeds.
struct Summary {
    runs: Vec<Rows>,
    final_j: (f64, f64),
    /// mean final (J - J(0)) / (J* - J(0)).
    fraction: f64,
    t95_final: (f64, f64),
    /// Seeds that reached 95% of J* - J(0), and the mean iterations and env steps they took.
    reached: usize,
    t95_star: f64,
    steps95_star: f64,
}

fn summarise(runs: Vec<Rows>, opt: Optimum) -> Summary {
    let finals: Vec<f64> = runs.iter().map(|r| r[r.len() - 1][1]).collect();
    let final_j = mean_sd(&finals);
    let hits: Vec<[f64; 5]> = runs
        .iter()
        .filter_map(|r| first_95(r, opt.j_star).copied())
        .collect();
    Summary {
        final_j,
        fraction: (final_j.0 - opt.j0) / (opt.j_star - opt.j0),
        t95_final: mean_sd(&runs.iter().map(t95_final).collect::<Vec<_>>()),
        reached: hits.len(),
        t95_star: mean_sd(&hits.iter().map(|r| r[0]).collect::<Vec<_>>()).0,
        steps95_star: mean_sd(&hits.iter().map(|r| r[4]).collect::<Vec<_>>()).0,
        runs,
    }
}

/// Every (family, setting) of one part, summarised.
fn part(results: &Results, name: &str, opt: Optimum) -> Part {
    let mut g: BTreeMap<(String, String), Vec<Rows>> = BTreeMap::new();
    for ((p, f, s, _), rows) in results {
        if p == name {
            g.entry((f.clone(), s.clone()))
                .or_default()
                .push(rows.clone());
        }
    }
    g.into_iter()
        .map(|(k, runs)| (k, summarise(runs, opt)))
        .collect()
}

/// The grids of the step-size sweep (docs/REPRODUCTION.md, "Step sizes").
fn sweep_methods() -> Vec<Method> {
    let h = |a: f64, b: f64| StepSize::Harmonic { a, b };
    let c = |value: f64| StepSize::Constant { value };
    let mut m = Vec::new();
    for variant in VARIANTS {
        let grid: Vec<StepSize> = match (variant.estimator, variant.baseline, variant.optimizer) {
            (_, _, Optimizer::Adam { .. } | Optimizer::RmsProp { .. }) => {
                vec![c(0.01), c(0.03), h(200.0, 10000.0), h(300.0, 10000.0)]
            }
            (GradientEstimator::EveryStep, QBaseline::None, _) => {
                vec![c(0.03), c(0.1), c(0.2), h(500.0, 5000.0)]
            }
            (GradientEstimator::EveryStep, _, _) => {
                vec![
                    c(0.1),
                    c(0.2),
                    c(0.4),
                    h(2500.0, 5000.0),
                    h(4000.0, 10000.0),
                ]
            }
            (_, QBaseline::None, _) => vec![
                h(50.0, 5000.0),
                h(30.0, 5000.0),
                h(100.0, 10000.0),
                c(0.003),
            ],
            (_, QBaseline::RunningMean { .. }, _) => {
                vec![h(50.0, 5000.0), h(100.0, 10000.0), c(0.005), c(0.01)]
            }
            (
                _,
                QBaseline::StateValues { .. }
                | QBaseline::ActionValues { .. }
                | QBaseline::LinearValues { .. },
                _,
            ) => {
                vec![c(0.03), c(0.05), c(0.07), h(1000.0, 20000.0)]
            }
            (_, QBaseline::RewardProfiles { .. }, _) => {
                vec![c(0.04), c(0.08), c(0.12), h(2400.0, 20000.0)]
            }
        };
        for step in grid {
            m.push(Method::Dscp {
                kappa_p: 2,
                variant,
                step,
            });
        }
    }
    for actor in [0.1, 0.3, 1.0, 3.0] {
        for critic in [0.1, 0.3, 1.0] {
            m.push(Method::Sac { actor, critic });
            m.push(Method::Dpg { actor, critic });
        }
    }
    m
}

/// DPG at its setting in `s`.
fn dpg_of(s: &Settings) -> Method {
    Method::Dpg {
        actor: s.dpg.0,
        critic: s.dpg.1,
    }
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

/// The methods of the comparison: every DSCP variant (kappa_p = 2), SAC and DPG, at `s`.
fn compared(s: &Settings) -> Vec<Method> {
    let mut methods: Vec<Method> = VARIANTS.iter().map(|&b| Method::dscp(2, b, s)).collect();
    methods.extend([
        Method::Sac {
            actor: s.sac.0,
            critic: s.sac.1,
        },
        Method::Dpg {
            actor: s.dpg.0,
            critic: s.dpg.1,
        },
    ]);
    methods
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

fn jobs_for(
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

fn data_line(csv: &mut String, key: &(String, String, String, u64), r: &[f64; 5]) {
    let (p, f, st, seed) = key;
    let _ = writeln!(
        csv,
        "{p},{f},\"{st}\",{seed},{},{},{},{},{}",
        r[0], r[4], r[1], r[2], r[3]
    );
}

fn write_data(out: &Path, results: &Results) -> Result<(), String> {
    let mut csv =
        String::from("part,method,setting,seed,iteration,env_steps,J,grad_norm,estimation_error\n");
    for (key, rows) in results {
        for r in rows {
            data_line(&mut csv, key, r);
        }
    }
    std::fs::write(out.join("data.csv"), csv).map_err(|e| e.to_string())
}
