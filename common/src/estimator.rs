//! The geometric 2-horizon gradient estimator (paper Section IV-B, Steps 1-2), as pure
//! functions. The agent core calls exactly these; the statistical tests call them too.

use crate::env::{gather_local, FactoredEnv};
use crate::params::{Params, Rows};
use crate::policy::CoupledSoftmax;
use crate::q_baseline::Subtract;
use crate::rng::{self, Stream};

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
    for (k, &(j, s, a)) in snapshot.iter().enumerate() {
        policy.probs(j, s, estimates, &mut probs);
        policy.add_grad_log_pi(j, i, s, a, &probs, weight(k), &mut g);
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
    local: &mut Vec<crate::env::LocalPair>,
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
    local: &mut Vec<crate::env::LocalPair>,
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

/// Knobs of `sample_gradients` that deliberately break the estimator, for testing the tests.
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

/// b_i of one sample for `sample_gradients`: called with (i, Q-hat_i, the snapshot of
/// N^{kappa_p}_i, N^{kappa_p+kappa_r}_i, their rewards since T1).
pub type SampleBaseline<'a> =
    dyn FnMut(usize, f64, &[(usize, usize, usize)], &[usize], &[&[f64]]) -> Subtract + 'a;

/// One draw of every agent's gradient estimate (eq. 16-18) under a common parameter table
/// theta that every agent knows exactly (theta-hat^i = theta), concatenated agent by agent
/// (length N d), with `baseline`'s b_i subtracted from Q-hat_i in eq. (18) (the paper's
/// estimator: `|_, _, _, _, _| Subtract::Same(0.0)`). Uses the
/// same horizon, rollout, Q-hat and g-hat code as the agent core.
#[allow(clippy::too_many_arguments)]
pub fn sample_gradients(
    env: &dyn FactoredEnv,
    policy: &CoupledSoftmax,
    kappa_p: u32,
    reward_radius: u32,
    graph: &crate::graph::Graph,
    gamma: f64,
    theta: &Params,
    law: EstimatorLaw,
    baseline: &mut SampleBaseline,
    rng: &mut Stream,
) -> Vec<f64> {
    let n = env.n_agents();
    let tables: Vec<Vec<f64>> = (0..n).map(|j| policy.table(j, theta)).collect();
    let mut h = Horizons::draw(rng, gamma);
    h.t1 += law.t1_offset;
    let mut states = initial_states(env, rng);
    let na = policy.n_actions();
    let mut actions = vec![0; n];
    let (mut rewards, mut next, mut local) = (Vec::new(), Vec::new(), Vec::new());
    let mut snap = Vec::new();
    let mut traj: Vec<Vec<f64>> = vec![Vec::new(); n];
    for tau in 0..h.steps() {
        for j in 0..n {
            let s = states[j];
            actions[j] = rng::categorical(rng, &tables[j][s * na..(s + 1) * na]);
        }
        if tau == h.t1 {
            snap = states.iter().zip(&actions).map(|(&s, &a)| (s, a)).collect();
        }
        env_step(
            env,
            &states,
            &actions,
            rng,
            &mut rewards,
            &mut next,
            &mut local,
        );
        if tau >= h.t1 {
            for j in 0..n {
                traj[j].push(rewards[j]);
            }
        }
        std::mem::swap(&mut states, &mut next);
    }
    let mut out = Vec::with_capacity(n * policy.dim());
    for i in 0..n {
        let reward_scope = graph.k_hop(i, reward_radius);
        let scope: Vec<&[f64]> = reward_scope.iter().map(|&j| traj[j].as_slice()).collect();
        let q = q_hat(&scope, law.q_discount, n);
        let snapshot: Vec<_> = graph
            .k_hop(i, kappa_p)
            .iter()
            .map(|&j| (j, snap[j].0, snap[j].1))
            .collect();
        let b = baseline(i, q, &snapshot, &reward_scope, &scope);
        out.extend(baselined_gradient(
            policy, i, &snapshot, theta, q, &b, gamma,
        ));
    }
    out
}
