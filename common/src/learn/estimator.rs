//! The geometric 2-horizon gradient estimator (paper Section IV-B, Steps 1-2), as pure
//! functions. The agent core calls exactly these; the statistical tests call them too.

use crate::model::env::{gather_local, FactoredEnv};
use crate::model::params::{Params, Rows};
use crate::model::policy::CoupledSoftmax;
use crate::model::rng::{self, Stream};
use serde::{Deserialize, Serialize};

/// eq. (16): neighbours' averaged Q-hat
/// (1/N) sum_{tau=0}^{T2} gamma^{tau/2} sum_{j in N^{kappa_p+kappa_r}_i} r_{j,T1+tau}.
/// `rewards[k][tau]` is r_{j_k, T1+tau} for the k-th agent of the scope (in sorted order);
/// `discount` is the per-step factor gamma^{1/2}.
pub fn q_hat(rewards: &[&[f64]], discount: f64, n_agents: usize) -> f64 {
    let len = rewards.first().map_or(0, |r| r.len());
    let mut q = 0.0;
    let mut weight = 1.0;
    for tau in 0..len {
        let mut step = 0.0;
        for r in rewards {
            step += r[tau];
        }
        q += weight * step;
        weight *= discount;
    }
    q / n_agents as f64
}

/// eq. (17): g-hat = sum_{j in N^{kappa_p}_i} grad_{theta_i} log pi_j(a_{j,T1} | s_{j,T1}),
/// each pi_j evaluated at agent i's estimates `estimates` (theta-hat^i).
/// `snapshot` lists (j, s_{j,T1}, a_{j,T1}) for j in N^{kappa_p}_i, sorted by j.
pub fn g_hat<R: Rows + ?Sized>(
    policy: &CoupledSoftmax,
    i: usize,
    snapshot: &[(usize, usize, usize)],
    estimates: &R,
) -> Vec<f64> {
    weighted_g_hat(policy, i, snapshot, estimates, |_| 1.0)
}

/// sum_{j in N^{kappa_p}_i} w_j grad_{theta_i} log pi_j(a_{j,T1} | s_{j,T1}), with w_j the
/// `weight` of the k-th term; g-hat of eq. (17) when every weight is 1.
pub fn weighted_g_hat<R: Rows + ?Sized>(
    policy: &CoupledSoftmax,
    i: usize,
    snapshot: &[(usize, usize, usize)],
    estimates: &R,
    weight: impl Fn(usize) -> f64,
) -> Vec<f64> {
    let mut g = vec![0.0; policy.dim()];
    let mut probs = vec![0.0; policy.n_actions()];
    add_weighted_g_hat(policy, i, snapshot, estimates, weight, &mut probs, &mut g);
    g
}

/// Adds sum_k w_k grad_{theta_i} log pi_{j_k}(a_k | s_k) to `g` (`probs`: scratch of |A|).
fn add_weighted_g_hat<R: Rows + ?Sized>(
    policy: &CoupledSoftmax,
    i: usize,
    snapshot: &[(usize, usize, usize)],
    estimates: &R,
    weight: impl Fn(usize) -> f64,
    probs: &mut [f64],
    g: &mut [f64],
) {
    for (k, &(j, s, a)) in snapshot.iter().enumerate() {
        policy.probs(j, s, estimates, probs);
        policy.add_grad_log_pi(j, i, s, a, probs, weight(k), g);
    }
}

/// What is subtracted from Q-hat_i in eq. (18): one b_i for every term, or one per term j of
/// g-hat (in the order of N^{kappa_p}_i); made by `q_baseline`.
#[derive(Clone, Debug, PartialEq)]
pub enum Subtract {
    Same(f64),
    PerTerm(Vec<f64>),
}

/// How an agent's gradient uses its episode (scenario field `gradient_estimator`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GradientEstimator {
    /// eq. (18): the one sample (s_{T1}, a_{T1}), scaled by 1/(1-gamma).
    #[default]
    Paper,
    /// Beyond the paper: the sum over every step tau = 0..=T1 of the episode
    /// (`every_step_gradient`; docs/VARIANCE_REDUCTION.md, "Every step").
    EveryStep,
}

impl GradientEstimator {
    pub fn every_step(self) -> bool {
        self == GradientEstimator::EveryStep
    }
}

/// Beyond the paper (`every_step`): eq. (16) started at each tau = 0..=T1,
/// Q-hat_{i,tau} = (1/N) sum_{k=0}^{T2} gamma^{k/2} sum_j r_{j,tau+k}. `rewards[k]` holds
/// r_{j_k, 0..=T1+T2} for the k-th agent of the scope; entry tau is Q-hat_{i,tau}.
pub fn q_hats(rewards: &[&[f64]], h: Horizons, discount: f64, n_agents: usize) -> Vec<f64> {
    let len = h.t2 as usize + 1;
    let mut slices: Vec<&[f64]> = Vec::with_capacity(rewards.len());
    (0..=h.t1 as usize)
        .map(|tau| {
            slices.clear();
            slices.extend(rewards.iter().map(|r| &r[tau..tau + len]));
            q_hat(&slices, discount, n_agents)
        })
        .collect()
}

/// Beyond the paper (`every_step`): sum_{tau=0}^{T1} sum_{j in N^{kappa_p}_i}
/// (Q-hat_{i,tau} - b_{j,tau}) grad_{theta_i} log pi_j(a_{j,tau} | s_{j,tau}), without eq.
/// (18)'s 1/(1-gamma): P(T1 >= tau) = gamma^tau gives it eq. (18)'s mean
/// (docs/VARIANCE_REDUCTION.md). `snapshots[tau]` lists (j, s_{j,tau}, a_{j,tau}) for
/// N^{kappa_p}_i, `q[tau]` is Q-hat_{i,tau} (`q_hats`), `b[tau]` the baseline at tau.
pub fn every_step_gradient<R: Rows + ?Sized>(
    policy: &CoupledSoftmax,
    i: usize,
    snapshots: &[Vec<(usize, usize, usize)>],
    estimates: &R,
    q: &[f64],
    b: &[Subtract],
) -> Vec<f64> {
    let mut g = vec![0.0; policy.dim()];
    let mut probs = vec![0.0; policy.n_actions()];
    for ((snapshot, &q), b) in snapshots.iter().zip(q).zip(b) {
        let weight = |k: usize| match b {
            Subtract::Same(b) => q - b,
            Subtract::PerTerm(b) => q - b[k],
        };
        add_weighted_g_hat(policy, i, snapshot, estimates, weight, &mut probs, &mut g);
    }
    g
}

/// eq. (18) with a baseline: (1/(1-gamma)) sum_j (Q-hat - b_j) grad log pi_j. With one b for
/// every term this is `coupled_gradient(q_hat - b, g_hat)` exactly (the paper's arithmetic,
/// bit for bit); a per-term b_j must not read a_{j,T1} (see `q_baseline`).
pub fn baselined_gradient<R: Rows + ?Sized>(
    policy: &CoupledSoftmax,
    i: usize,
    snapshot: &[(usize, usize, usize)],
    estimates: &R,
    q_hat: f64,
    b: &Subtract,
    gamma: f64,
) -> Vec<f64> {
    match b {
        Subtract::Same(b) => {
            let g = g_hat(policy, i, snapshot, estimates);
            coupled_gradient(q_hat - b, &g, gamma)
        }
        Subtract::PerTerm(b) => weighted_g_hat(policy, i, snapshot, estimates, |k| {
            (q_hat - b[k]) / (1.0 - gamma)
        }),
    }
}

/// eq. (18): the coupled policy-gradient estimate (1/(1-gamma)) Q-hat g-hat.
pub fn coupled_gradient(q_hat: f64, g_hat: &[f64], gamma: f64) -> Vec<f64> {
    let scale = q_hat / (1.0 - gamma);
    g_hat.iter().map(|g| scale * g).collect()
}

/// The horizons of one iteration (scenarios.md section 2), drawn first from the env stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Horizons {
    pub t1: u64,
    pub t2: u64,
}

impl Horizons {
    /// T1 ~ Geom(1 - gamma), T2 ~ Geom(1 - gamma^{1/2}), independent, on {0, 1, ...}.
    pub fn draw(rng: &mut Stream, gamma: f64) -> Horizons {
        let t1 = rng::geometric(rng, gamma.ln());
        let t2 = rng::geometric(rng, 0.5 * gamma.ln());
        Horizons { t1, t2 }
    }

    /// Number of action steps, tau = 0 ..= T1 + T2.
    pub fn steps(&self) -> u64 {
        self.t1 + self.t2 + 1
    }
}

/// s_0 ~ rho = prod_i rho_i.
pub fn initial_states(env: &dyn FactoredEnv, rng: &mut Stream) -> Vec<usize> {
    initial_states_by(env, |dist| rng::sample_outcome(rng, dist))
}

/// s_0 ~ rho, each agent's outcome (in agent order) chosen by `draw`.
pub fn initial_states_by(
    env: &dyn FactoredEnv,
    mut draw: impl FnMut(&[(usize, f64)]) -> usize,
) -> Vec<usize> {
    (0..env.n_agents()).map(|i| draw(env.initial(i))).collect()
}

/// One lockstep environment step: r_{i,tau} for every agent and s_{tau+1}.
pub fn env_step(
    env: &dyn FactoredEnv,
    states: &[usize],
    actions: &[usize],
    rng: &mut Stream,
    rewards: &mut Vec<f64>,
    next: &mut Vec<usize>,
    local: &mut Vec<crate::model::env::LocalPair>,
) {
    let draw = |dist: &[(usize, f64)]| rng::sample_outcome(rng, dist);
    env_step_by(env, states, actions, draw, rewards, next, local);
}

/// `env_step` with each agent's next state (in agent order) chosen by `draw`: from the run's
/// stream, or from the uniforms a served model was given (`served::reference_answer`).
pub fn env_step_by(
    env: &dyn FactoredEnv,
    states: &[usize],
    actions: &[usize],
    mut draw: impl FnMut(&[(usize, f64)]) -> usize,
    rewards: &mut Vec<f64>,
    next: &mut Vec<usize>,
    local: &mut Vec<crate::model::env::LocalPair>,
) {
    rewards.clear();
    next.clear();
    for i in 0..env.n_agents() {
        gather_local(env, i, states, actions, local);
        rewards.push(env.reward(i, local));
    }
    for i in 0..env.n_agents() {
        next.push(draw(env.transition(i, states[i], actions[i])));
    }
}

/// Knobs of `Sampler` that deliberately break the estimator, for testing the tests.
#[derive(Clone, Copy, Debug)]
pub struct EstimatorLaw {
    /// Per-step discount of eq. (16); the paper's is gamma^{1/2}.
    pub q_discount: f64,
    /// Added to T1; the paper's is 0 (T1 on {0, 1, ...}).
    pub t1_offset: u64,
}

impl EstimatorLaw {
    pub fn paper(gamma: f64) -> EstimatorLaw {
        EstimatorLaw {
            q_discount: gamma.sqrt(),
            t1_offset: 0,
        }
    }
}

/// b_i of one sample for `Sampler::gradients`: called with (i, Q-hat_i, the snapshot of
/// N^{kappa_p}_i, N^{kappa_p+kappa_r}_i, their rewards since T1).
pub type SampleBaseline<'a> =
    dyn FnMut(usize, f64, &[(usize, usize, usize)], &[usize], &[&[f64]]) -> Subtract + 'a;

/// One episode of every agent under a common parameter table: the horizons, and s_tau, a_tau
/// (agent by agent) and r_{j,tau} (`rewards[j][tau]`) for tau = 0..=T1+T2.
pub(crate) struct Episode {
    pub(crate) h: Horizons,
    pub(crate) states: Vec<Vec<usize>>,
    pub(crate) actions: Vec<Vec<usize>>,
    pub(crate) rewards: Vec<Vec<f64>>,
}

fn sample_episode(
    env: &dyn FactoredEnv,
    policy: &CoupledSoftmax,
    gamma: f64,
    tables: &[Vec<f64>],
    law: EstimatorLaw,
    rng: &mut Stream,
) -> Episode {
    let n = env.n_agents();
    let mut h = Horizons::draw(rng, gamma);
    h.t1 += law.t1_offset;
    let mut states = initial_states(env, rng);
    let na = policy.n_actions();
    let mut actions = vec![0; n];
    let (mut rewards, mut next, mut local) = (Vec::new(), Vec::new(), Vec::new());
    let mut ep = Episode {
        h,
        states: Vec::new(),
        actions: Vec::new(),
        rewards: vec![Vec::new(); n],
    };
    for _ in 0..h.steps() {
        for j in 0..n {
            let s = states[j];
            actions[j] = rng::categorical(rng, &tables[j][s * na..(s + 1) * na]);
        }
        ep.states.push(states.clone());
        ep.actions.push(actions.clone());
        env_step(
            env,
            &states,
            &actions,
            rng,
            &mut rewards,
            &mut next,
            &mut local,
        );
        for (row, &r) in ep.rewards.iter_mut().zip(&rewards) {
            row.push(r);
        }
        std::mem::swap(&mut states, &mut next);
    }
    ep
}

impl Episode {
    /// (j, s_{j,tau}, a_{j,tau}) for the agents of `scope`.
    pub(crate) fn snapshot(&self, tau: usize, scope: &[usize]) -> Vec<(usize, usize, usize)> {
        scope
            .iter()
            .map(|&j| (j, self.states[tau][j], self.actions[tau][j]))
            .collect()
    }
}

/// What drawing gradient samples at a fixed theta needs of a scenario: its environment,
/// policy, graph, gamma and radii (`Sampler::of` a built setup).
pub struct Sampler<'a> {
    pub env: &'a dyn FactoredEnv,
    pub policy: &'a CoupledSoftmax,
    pub gamma: f64,
    /// (N^{kappa_p+kappa_r}_i, N^{kappa_p}_i) for every agent i, built once: the BFS per
    /// agent and sample was a quarter of a statistical test's time.
    balls: Vec<(Vec<usize>, Vec<usize>)>,
    /// pi_j(. | .) for every j at the last theta asked for: the tests draw 10^5 samples at
    /// one theta, and the tables were rebuilt for each.
    tables: std::cell::RefCell<Option<(Params, Vec<Vec<f64>>)>>,
}

impl<'a> Sampler<'a> {
    pub fn of(p: crate::model::problem::Problem<'a>) -> Sampler<'a> {
        let reward_radius = p.reward_radius();
        let balls = (0..p.env.n_agents())
            .map(|i| (p.graph.k_hop(i, reward_radius), p.graph.k_hop(i, p.kappa_p)))
            .collect();
        Sampler {
            env: p.env,
            policy: p.policy,
            gamma: p.gamma,
            balls,
            tables: std::cell::RefCell::new(None),
        }
    }

    /// One draw of every agent's gradient estimate (eq. 16-18) under a common parameter
    /// table theta that every agent knows exactly (theta-hat^i = theta), concatenated agent
    /// by agent (length N d), with `baseline`'s b_i subtracted from Q-hat_i in eq. (18) (the
    /// paper's estimator: `|_, _, _, _, _| Subtract::Same(0.0)`). Uses the same horizon,
    /// rollout, Q-hat and g-hat code as the agent core.
    pub fn gradients(
        &self,
        theta: &Params,
        law: EstimatorLaw,
        baseline: &mut SampleBaseline,
        rng: &mut Stream,
    ) -> Vec<f64> {
        let ep = self.episode(theta, law, rng);
        let t1 = ep.h.t1 as usize;
        self.per_agent(|i, reward_scope, policy_scope| {
            let scope: Vec<&[f64]> = reward_scope.iter().map(|&j| &ep.rewards[j][t1..]).collect();
            let q = q_hat(&scope, law.q_discount, self.env.n_agents());
            let snapshot = ep.snapshot(t1, policy_scope);
            let b = baseline(i, q, &snapshot, reward_scope, &scope);
            baselined_gradient(self.policy, i, &snapshot, theta, q, &b, self.gamma)
        })
    }

    /// `gradients` for the every-step estimator (beyond the paper, `every_step_gradient`):
    /// the same episode, every tau <= T1 used.
    pub fn every_step_gradients(
        &self,
        theta: &Params,
        law: EstimatorLaw,
        baseline: &mut EveryStepBaseline,
        rng: &mut Stream,
    ) -> Vec<f64> {
        let ep = self.episode(theta, law, rng);
        self.per_agent(|i, reward_scope, policy_scope| {
            let scope: Vec<&[f64]> = reward_scope.iter().map(|&j| &ep.rewards[j][..]).collect();
            let q = q_hats(&scope, ep.h, law.q_discount, self.env.n_agents());
            let snapshots: Vec<_> = (0..=ep.h.t1 as usize)
                .map(|tau| ep.snapshot(tau, policy_scope))
                .collect();
            let b = baseline(i, &q, &snapshots, reward_scope, &scope, ep.h);
            every_step_gradient(self.policy, i, &snapshots, theta, &q, &b)
        })
    }

    /// One episode under theta, with the policy tables of the last call when theta is the same.
    pub(crate) fn episode(&self, theta: &Params, law: EstimatorLaw, rng: &mut Stream) -> Episode {
        let mut cache = self.tables.borrow_mut();
        // Bit for bit (0.0 == -0.0 would reuse tables of another theta).
        let same = |at: &Params| {
            at.d() == theta.d()
                && at.as_slice().len() == theta.as_slice().len()
                && at
                    .as_slice()
                    .iter()
                    .zip(theta.as_slice())
                    .all(|(a, b)| a.to_bits() == b.to_bits())
        };
        if !cache.as_ref().is_some_and(|(at, _)| same(at)) {
            let n = self.env.n_agents();
            let tables = (0..n).map(|j| self.policy.table(j, theta)).collect();
            *cache = Some((theta.clone(), tables));
        }
        let (_, tables) = cache.as_ref().expect("filled above");
        sample_episode(self.env, self.policy, self.gamma, tables, law, rng)
    }

    /// Agent by agent: `grad(i, N^{kappa_p+kappa_r}_i, N^{kappa_p}_i)`, concatenated.
    pub(crate) fn per_agent(
        &self,
        mut grad: impl FnMut(usize, &[usize], &[usize]) -> Vec<f64>,
    ) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.env.n_agents() * self.policy.dim());
        for (i, (reward_scope, policy_scope)) in self.balls.iter().enumerate() {
            out.extend(grad(i, reward_scope, policy_scope));
        }
        out
    }
}

/// b_{i,tau} for tau = 0..=T1 of one sample for `Sampler::every_step_gradients`: called with
/// (i, Q-hat_{i,tau} by tau, the snapshots of N^{kappa_p}_i by tau, N^{kappa_p+kappa_r}_i,
/// their rewards r_{0..=T1+T2}, the horizons); see `Baseline::take_every_step`.
pub type EveryStepBaseline<'a> = dyn FnMut(
        usize,
        &[f64],
        &[Vec<(usize, usize, usize)>],
        &[usize],
        &[&[f64]],
        Horizons,
    ) -> Vec<Subtract>
    + 'a;
