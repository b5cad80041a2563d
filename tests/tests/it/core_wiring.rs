//! The agent core computes exactly the paper's update from what the environment did: for
//! every iteration and agent, theta_{i,t+1} - theta_{i,t} equals eta_t times eq. (18) built
//! by the pure estimator functions from the environment's own trace (rewards of
//! N^{kappa_p+kappa_r}_i over T1..=T1+T2, snapshot of N^{kappa_p}_i at T1, the agent's
//! estimates theta-hat^i). Bit-identical, for kappa_p = 0, 1, 2.

use common::learn::estimator::{coupled_gradient, g_hat, q_hat};
use common::run::sim::InProcess;
use dscp_tests::spec;
use std::sync::Arc;

#[test]
fn core_update_is_eq_18_on_the_env_trace() {
    for kappa_p in 0..=2 {
        let mut sp = spec("paper-path-planning");
        sp.kappa_p = kappa_p;
        let s = Arc::new(sp.build().unwrap());
        let mut sim = InProcess::new(s.clone());
        sim.env_mut().set_tracing(true);
        let mut nonzero = 0;
        for t in 1..=60u64 {
            let before = sim.thetas();
            sim.run_iteration().unwrap();
            let trace = sim.env().trace().unwrap().to_vec();
            // The horizons: T1 + T2 + 1 steps; find T1 from the agents' own stream-free record:
            // the env core draws them first from its stream, so redraw them here.
            let mut rng = common::model::rng::stream(s.spec.seed, common::model::rng::Who::Env, t);
            let h = common::learn::estimator::Horizons::draw(&mut rng, s.gamma());
            assert_eq!(trace.len() as u64, h.steps());
            let eta = s.spec.step_size.at(t);
            for (i, agent) in sim.agents().iter().enumerate() {
                let scope = s.graph.k_hop(i, s.reward_radius());
                let rewards: Vec<Vec<f64>> = scope
                    .iter()
                    .map(|&j| {
                        trace[h.t1 as usize..]
                            .iter()
                            .map(|st| st.rewards[j])
                            .collect()
                    })
                    .collect();
                let refs: Vec<&[f64]> = rewards.iter().map(|r| r.as_slice()).collect();
                let q = q_hat(&refs, s.gamma().sqrt(), s.n());
                let snap = &trace[h.t1 as usize];
                let snapshot: Vec<_> = s
                    .graph
                    .k_hop(i, kappa_p)
                    .iter()
                    .map(|&j| (j, snap.states[j], snap.actions[j]))
                    .collect();
                let g = g_hat(&s.policy, i, &snapshot, agent.estimates());
                let grad = coupled_gradient(q, &g, s.gamma());
                for (k, gr) in grad.iter().enumerate() {
                    let expected = before.row(i)[k] + eta * gr;
                    assert_eq!(
                        agent.theta()[k].to_bits(),
                        expected.to_bits(),
                        "kappa_p {kappa_p}, t {t}, agent {i}, coordinate {k}"
                    );
                    nonzero += (*gr != 0.0) as usize;
                }
            }
            assert_eq!(sim.stats().dropped, 0, "{:?}", sim.stats().drop_reasons);
        }
        assert!(nonzero > 100, "the updates were mostly zero ({nonzero})");
    }
}
