//! The baselines of the paper's Section VI, run in process on the same environments, and
//! the exact reference.
//!
//! Both learned baselines use independent local softmax policies pi_i(a | s_i) =
//! softmax(theta_i[s_i, .]) starting at 0 (the kappa_p = 0 policy class), tabular truncated
//! critics over the kappa-hop neighbourhood (sparse tables of visited entries), constant
//! rates, and one episode per iteration: s_0 ~ rho, then `episode_len` steps (by default
//! the mean DSCP rollout length E[T1] + E[T2] + 1, so every method sees the same number of
//! environment steps per iteration). Every draw comes from the keyed streams of
//! (seed, who, iteration).
//!
//! - `Sac`: the scalable actor-critic of Qu, Wierman, Li (L4DC 2020), discounted and tabular,
//!   following the authors' public code: SARSA-style TD target with the agent's own reward,
//!   Q_i(z_{N^k_i}(t)) += alpha (r_i(t) + gamma Q_i(z_{N^k_i}(t+1)) - Q_i(z_{N^k_i}(t)));
//!   actor theta_i += eta gamma^t (1/N) sum_{j in N^k_i} Q_j(z_{N^k_j}(t)) grad log pi_i(a_i(t) | s_i(t)),
//!   the critic updated first.
//! - `Dpg`: distributed policy gradient with a truncated local state-value critic (Liu, Wei,
//!   Ying, arXiv 2212.06357; the text was not at hand, so this is the closest faithful form):
//!   V_i(s_{N^k_i}) learnt by TD(0) with the agent's own reward, delta_i(t) = r_i(t) +
//!   gamma V_i(s_{N^k_i}(t+1)) - V_i(s_{N^k_i}(t)) as the advantage, actor
//!   theta_i += eta gamma^t (1/N) sum_{j in N^k_i} delta_j(t) grad log pi_i(a_i(t) | s_i(t)).
//! - `ExactAscent`: centralised gradient ascent on the exact J of the DSCP policy class,
//!   theta += eta grad J(theta), from theta = 0: the best this class reaches by ascent.

use crate::learn::estimator::{env_step, initial_states};
use crate::learn::exact::Exact;
use crate::model::env::FactoredEnv;
use crate::model::params::Params;
use crate::model::policy::CoupledSoftmax;
use crate::model::rng::{categorical, stream, Who};
use crate::protocol::env_core::StepRecord;
use crate::protocol::scenario::Setup;
use std::collections::HashMap;
use std::sync::Arc;

/// Settings shared by the learned baselines.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct BaselineConfig {
    /// Truncation radius kappa of the critics.
    pub kappa: u32,
    /// Critic rate alpha.
    pub critic_rate: f64,
    /// Actor rate eta.
    pub actor_rate: f64,
    /// Steps per episode (one episode per iteration).
    pub episode_len: usize,
}

impl BaselineConfig {
    /// Rates of about 1e-2 (the authors' code), kappa = 1, DSCP's mean rollout length.
    pub fn default_for(setup: &Setup) -> BaselineConfig {
        let g = setup.gamma();
        let len = g / (1.0 - g) + g.sqrt() / (1.0 - g.sqrt()) + 1.0;
        BaselineConfig {
            kappa: 1,
            critic_rate: 0.01,
            actor_rate: 0.01,
            episode_len: len.round() as usize,
        }
    }
}

/// A sparse table over the joint local values of a neighbourhood (a mixed-radix key).
#[derive(Default)]
struct Table {
    values: HashMap<u64, f64>,
}

impl Table {
    fn get(&self, k: u64) -> f64 {
        self.values.get(&k).copied().unwrap_or(0.0)
    }
    fn add(&mut self, k: u64, dv: f64) {
        *self.values.entry(k).or_insert(0.0) += dv;
    }
}

/// Key of the joint value of `scope`, each member's value given by `value(j)` < `radix`.
pub fn neighbourhood_key(scope: &[usize], radix: u64, value: impl Fn(usize) -> u64) -> u64 {
    scope.iter().fold(0u64, |acc, &j| {
        acc.checked_mul(radix)
            .and_then(|x| x.checked_add(value(j)))
            .expect("key fits in 64 bits")
    })
}

/// Which critic a learned baseline keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Critic {
    /// Q over (s, a) of N^k_i.
    StateAction,
    /// V over s of N^k_i.
    State,
}

/// The learned baselines: independent softmax policies and truncated tabular critics.
pub struct LocalActorCritic {
    setup: Arc<Setup>,
    policy: CoupledSoftmax,
    cfg: BaselineConfig,
    critic: Critic,
    scopes: Vec<Vec<usize>>,
    tables: Vec<Table>,
    theta: Params,
    completed: u64,
    trace: Option<Vec<StepRecord>>,
}

/// Qu, Wierman, Li (2020): truncated Q critics.
pub fn sac(setup: Arc<Setup>, cfg: BaselineConfig) -> LocalActorCritic {
    LocalActorCritic::new(setup, cfg, Critic::StateAction)
}

/// Liu, Wei, Ying (2022): truncated state-value critics.
pub fn dpg(setup: Arc<Setup>, cfg: BaselineConfig) -> LocalActorCritic {
    LocalActorCritic::new(setup, cfg, Critic::State)
}

impl LocalActorCritic {
    fn new(setup: Arc<Setup>, cfg: BaselineConfig, critic: Critic) -> LocalActorCritic {
        let n = setup.n();
        let policy = setup.policy.independent(&setup.graph);
        let scopes = (0..n).map(|i| setup.graph.k_hop(i, cfg.kappa)).collect();
        LocalActorCritic {
            theta: Params::zeros(n, policy.dim()),
            policy,
            cfg,
            critic,
            scopes,
            tables: (0..n).map(|_| Table::default()).collect(),
            completed: 0,
            trace: None,
            setup,
        }
    }

    /// The independent-softmax policy class (kappa_p = 0) these baselines learn in.
    pub fn policy(&self) -> &CoupledSoftmax {
        &self.policy
    }

    pub fn thetas(&self) -> &Params {
        &self.theta
    }

    pub fn completed(&self) -> u64 {
        self.completed
    }

    /// Keep the steps of each episode (for tests).
    pub fn set_tracing(&mut self, on: bool) {
        self.trace = on.then(Vec::new);
    }

    pub fn trace(&self) -> Option<&[StepRecord]> {
        self.trace.as_deref()
    }

    /// Agent i's critic value at the joint (states, actions) of its neighbourhood.
    pub fn critic_value(&self, i: usize, states: &[usize], actions: &[usize]) -> f64 {
        self.tables[i].get(self.key(i, states, actions))
    }

    /// The critic's key of agent i's neighbourhood in (states, actions).
    fn key(&self, i: usize, states: &[usize], actions: &[usize]) -> u64 {
        let na = self.setup.env.n_actions() as u64;
        let ns = self.setup.env.n_states() as u64;
        match self.critic {
            Critic::StateAction => neighbourhood_key(&self.scopes[i], ns * na, |j| {
                states[j] as u64 * na + actions[j] as u64
            }),
            Critic::State => neighbourhood_key(&self.scopes[i], ns, |j| states[j] as u64),
        }
    }

    /// One episode: critic and actor updates at every step.
    pub fn run_iteration(&mut self) -> u64 {
        self.episode(true, None)
    }

    /// Sets theta (for `episode_gradient` at a chosen point of the kappa_p = 0 class).
    pub fn set_theta(&mut self, theta: Params) {
        assert_eq!(
            theta.as_slice().len(),
            self.theta.as_slice().len(),
            "theta's shape"
        );
        self.theta = theta;
    }

    /// The actor's own gradient estimate of one episode at a fixed theta (`dscp bias`):
    /// sum_t gamma^t (1/N) sum_{j in N^k_i} signal_j grad log pi_i(a_i(t) | s_i(t)) for every
    /// agent i (concatenated), the step the actor would take divided by its rate, theta left
    /// as it is. The critic learns as in a run when `learn_critic`, else it stays frozen.
    pub fn episode_gradient(&mut self, learn_critic: bool) -> Vec<f64> {
        let mut g = vec![0.0; self.theta.as_slice().len()];
        self.episode(learn_critic, Some(&mut g));
        g
    }

    /// One episode: the critic learns if `learn_critic`; the actor steps theta, or (with
    /// `gradient`) adds its unscaled steps there instead.
    fn episode(&mut self, learn_critic: bool, mut gradient: Option<&mut [f64]>) -> u64 {
        let t = self.completed + 1;
        let s = self.setup.clone();
        let env: &dyn FactoredEnv = &*s.env;
        let n = s.n();
        let na = env.n_actions();
        let gamma = s.gamma();
        let mut env_rng = stream(s.spec.seed, Who::Env, t);
        let mut rngs: Vec<_> = (0..n)
            .map(|i| stream(s.spec.seed, Who::Agent(i), t))
            .collect();
        let mut states = initial_states(env, &mut env_rng);
        let mut probs = vec![0.0; na];
        let act = |theta: &Params,
                   i: usize,
                   st: usize,
                   rng: &mut crate::model::rng::Stream,
                   probs: &mut Vec<f64>| {
            self.policy.probs(i, st, theta, probs);
            categorical(rng, probs)
        };
        let mut actions: Vec<usize> = (0..n)
            .map(|i| act(&self.theta, i, states[i], &mut rngs[i], &mut probs))
            .collect();
        let (mut rewards, mut next, mut local) = (Vec::new(), Vec::new(), Vec::new());
        let mut disc = 1.0;
        let mut signal = vec![0.0; n];
        if let Some(tr) = &mut self.trace {
            tr.clear();
        }
        for _ in 0..self.cfg.episode_len {
            env_step(
                env,
                &states,
                &actions,
                &mut env_rng,
                &mut rewards,
                &mut next,
                &mut local,
            );
            if let Some(tr) = &mut self.trace {
                tr.push(StepRecord {
                    states: states.clone(),
                    actions: actions.clone(),
                    rewards: rewards.clone(),
                });
            }
            let next_actions: Vec<usize> = (0..n)
                .map(|i| act(&self.theta, i, next[i], &mut rngs[i], &mut probs))
                .collect();
            // Critic (SARSA for Q, TD(0) for V), then each agent's signal for the actor.
            for i in 0..n {
                let (k, k2) = (
                    self.key(i, &states, &actions),
                    self.key(i, &next, &next_actions),
                );
                let td = rewards[i] + gamma * self.tables[i].get(k2) - self.tables[i].get(k);
                if learn_critic {
                    self.tables[i].add(k, self.cfg.critic_rate * td);
                }
                signal[i] = match self.critic {
                    // SAC weighs the actor by the freshly updated Q.
                    Critic::StateAction => self.tables[i].get(k),
                    // DPG's advantage is the TD error of this step, before the update.
                    Critic::State => td,
                };
            }
            // Actor: theta_i += eta gamma^t (1/N) sum_{j in N^k_i} signal_j grad log pi_i.
            for i in 0..n {
                let w: f64 = self.scopes[i].iter().map(|&j| signal[j]).sum::<f64>() / n as f64;
                self.policy.probs(i, states[i], &self.theta, &mut probs);
                let (scale, row) = match gradient.as_deref_mut() {
                    None => (self.cfg.actor_rate * disc * w, self.theta.row_mut(i)),
                    Some(g) => {
                        let d = self.policy.dim();
                        (disc * w, &mut g[i * d..(i + 1) * d])
                    }
                };
                self.policy
                    .add_grad_log_pi(i, i, states[i], actions[i], &probs, scale, row);
            }
            disc *= gamma;
            states.clone_from(&next);
            actions = next_actions;
        }
        self.completed = t;
        t
    }
}

/// Centralised gradient ascent on the exact J.
pub struct ExactAscent<'a> {
    exact: Exact<'a>,
    pub theta: Params,
    pub step: f64,
    completed: u64,
}

impl<'a> ExactAscent<'a> {
    pub fn new(setup: &'a Setup, step: f64) -> ExactAscent<'a> {
        ExactAscent {
            exact: Exact::new(setup.problem()),
            theta: Params::zeros(setup.n(), setup.dim()),
            step,
            completed: 0,
        }
    }

    /// theta += step grad J(theta); returns J and ||grad J|| before the step.
    pub fn run_iteration(&mut self) -> (f64, f64) {
        let ev = self.exact.evaluate(&self.theta, true);
        let g = ev.gradient.expect("asked for");
        for (th, gr) in self.theta.as_mut_slice().iter_mut().zip(g.as_slice()) {
            *th += self.step * gr;
        }
        self.completed += 1;
        (ev.objective, g.norm())
    }

    pub fn completed(&self) -> u64 {
        self.completed
    }
}

/// Where `ascend_to_stationary` stopped.
pub struct Stationary {
    pub theta: Params,
    /// J(theta) and ||grad J(theta)|| there.
    pub objective: f64,
    pub grad_norm: f64,
    /// Accepted ascent steps, and exact evaluations (with gradient) in all.
    pub steps: u64,
    pub evaluations: u64,
    /// ||grad J|| reached the tolerance (otherwise the evaluation budget ran out).
    pub converged: bool,
}

/// The optimum of the policy class, by exact gradient ascent from `start` (theta = 0 for
/// J*; a run's final theta for `dscp optimum --from`) until ||grad J|| < `tol`: steps of eta grad J with Armijo backtracking (halve eta until
/// J rises by at least 1e-4 eta ||grad J||^2) and growth (double eta after each accepted
/// step, up to `max_step`), so it crosses the flat stretches that a fixed step takes tens of
/// thousands of steps for. Without the cap the steps grow until the softmax saturates on a
/// plateau where the gradient vanishes below a J that smaller steps pass (measured on the
/// paper scenario), so a small gradient is a stationary point, not a proof of the optimum.
/// `progress(steps, J, ||grad J||, eta)` is called after every accepted step.
pub fn ascend_to_stationary(
    setup: &Setup,
    start: Params,
    tol: f64,
    max_step: f64,
    max_evaluations: u64,
    mut progress: impl FnMut(u64, f64, f64, f64),
) -> Stationary {
    let exact = Exact::new(setup.problem());
    let mut theta = start;
    let mut ev = exact.evaluate(&theta, true);
    let mut grad = ev.gradient.take().expect("asked for");
    let (mut steps, mut evaluations, mut eta) = (0u64, 1u64, 1.0f64);
    let mut trial = theta.clone();
    while grad.norm() >= tol && evaluations < max_evaluations {
        let g2 = grad.norm().powi(2);
        for ((t, th), g) in trial
            .as_mut_slice()
            .iter_mut()
            .zip(theta.as_slice())
            .zip(grad.as_slice())
        {
            *t = th + eta * g;
        }
        let next = exact.evaluate(&trial, true);
        evaluations += 1;
        if next.objective >= ev.objective + 1e-4 * eta * g2 {
            std::mem::swap(&mut theta, &mut trial);
            ev = next;
            grad = ev.gradient.take().expect("asked for");
            steps += 1;
            eta = (eta * 2.0).min(max_step);
            progress(steps, ev.objective, grad.norm(), eta);
        } else {
            eta /= 2.0;
            if eta < 1e-12 {
                break;
            }
        }
    }
    Stationary {
        grad_norm: grad.norm(),
        converged: grad.norm() < tol,
        objective: ev.objective,
        theta,
        steps,
        evaluations,
    }
}
