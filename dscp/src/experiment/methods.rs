//! The methods of the experiments: the DSCP variants and their recorded step sizes, SAC and
//! DPG, the sweep's grids and the comparison's list.

use common::learn::critic::CriticSpec;
use common::learn::estimator::GradientEstimator;
use common::learn::optimizer::Optimizer;
use common::learn::q_baseline::QBaseline;
use common::learn::schedule::StepSize;

/// A DSCP variant: how the gradient uses the episode, the baseline subtracted from Q-hat and
/// the local update (the paper's: eq. (18), none, eq. (19)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Variant {
    pub(super) estimator: GradientEstimator,
    pub(super) baseline: QBaseline,
    pub(super) optimizer: Optimizer,
    /// The critic's lambda-returns (issue 33), None = the Monte Carlo Q-hat.
    pub(super) critic: Option<CriticSpec>,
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
        critic: None,
    }
}

/// `v` with the critic's lambda-returns at `lambda` (critic rate 0.02).
const fn with_critic(v: Variant, lambda: f64) -> Variant {
    Variant {
        critic: Some(CriticSpec { lambda, rate: 0.02 }),
        ..v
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
pub(super) const ES_VR: Variant = variant(
    EVERY_STEP,
    QBaseline::RewardProfiles { rate: 0.003 },
    Optimizer::Sgd,
);
/// ES_VR under Adam: the README's recommended DSCP.
pub(super) const ES_VR_ADAM: Variant =
    variant(EVERY_STEP, QBaseline::RewardProfiles { rate: 0.003 }, ADAM);

/// The recommended DSCP with a learned critic (beyond the paper; common/src/learn/critic.rs),
/// at the recommended setting's step size: lambda = 0.9 and 0.5.
const CRITIC_VARIANTS: [Variant; 2] = [with_critic(ES_VR_ADAM, 0.9), with_critic(ES_VR_ADAM, 0.5)];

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
    if let Some(c) = v.critic {
        s.push_str(&format!("-C{}", c.lambda));
    }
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
pub(super) struct Settings {
    /// The step size of each DSCP variant (`VARIANTS`).
    pub(super) steps: Vec<(Variant, StepSize)>,
    pub(super) sac: (f64, f64),
    pub(super) dpg: (f64, f64),
}

impl Settings {
    pub(super) fn recorded() -> Settings {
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
                .chain(CRITIC_VARIANTS.map(|v| (v, RECORDED_ES_VR_ADAM)))
                .collect(),
            sac: (0.3, 1.0),
            dpg: (1.0, 0.1),
        }
    }

    pub(super) fn step(&self, b: Variant) -> StepSize {
        self.steps
            .iter()
            .find(|x| x.0 == b)
            .map(|x| x.1)
            .expect("every variant has a step size")
    }

    pub(super) fn set_step(&mut self, b: Variant, step: StepSize) {
        if let Some(x) = self.steps.iter_mut().find(|x| x.0 == b) {
            x.1 = step;
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub(super) enum Method {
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
    pub(super) fn dscp(kappa_p: u32, variant: Variant, s: &Settings) -> Method {
        Method::Dscp {
            kappa_p,
            variant,
            step: s.step(variant),
        }
    }
    pub(super) fn paper(kappa_p: u32, s: &Settings) -> Method {
        Method::dscp(kappa_p, PAPER, s)
    }
    pub(super) fn vr(kappa_p: u32, s: &Settings) -> Method {
        Method::dscp(kappa_p, VR, s)
    }
    /// The method, without its step sizes.
    pub(super) fn family(&self) -> String {
        match self {
            Method::Dscp {
                kappa_p, variant, ..
            } => format!("{} kappa_p={kappa_p}", prefix(*variant)),
            Method::Sac { .. } => "SAC".into(),
            Method::Dpg { .. } => "DPG".into(),
        }
    }
    /// Its step sizes.
    pub(super) fn setting(&self) -> String {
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

/// The grids of the step-size sweep (docs/REPRODUCTION.md, "Step sizes").
pub(super) fn sweep_methods() -> Vec<Method> {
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
pub(super) fn dpg_of(s: &Settings) -> Method {
    Method::Dpg {
        actor: s.dpg.0,
        critic: s.dpg.1,
    }
}

/// The methods of the comparison: every DSCP variant (kappa_p = 2), SAC and DPG, at `s`.
pub(super) fn compared(s: &Settings) -> Vec<Method> {
    let mut methods: Vec<Method> = VARIANTS
        .iter()
        .chain(&CRITIC_VARIANTS)
        .map(|&b| Method::dscp(2, b, s))
        .collect();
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
