//! The environment rules, case by case: path planning (paper Section VI-A, rules i-iii,
//! collisions on the same edge at the same step among 1-hop neighbours, the free
//! destination and its literal variant) and wireless power control (Remark 1).

use common::model::env::power_control::{PowerControl, PowerControlParams};
use common::model::env::FactoredEnv;
use common::model::graph::Graph;
use dscp_tests::{setup, spec};

// Paper map indices: b1..b5 = 0..4, c1..c4 = 5..8, d1..d3 = 9..11, e = 12.
const B1: usize = 0;
const B2: usize = 1;
const B3: usize = 2;
const C1: usize = 5;
const C2: usize = 6;
const D1: usize = 9;
const E: usize = 12;

fn next(env: &dyn FactoredEnv, s: usize, a: usize) -> usize {
    let t = env.transition(0, s, a);
    assert_eq!(t.len(), 1, "deterministic");
    t[0].0
}

#[test]
fn path_planning_transitions_follow_rules_i_to_iii() {
    let s = setup("paper-path-planning");
    let env = &*s.env;
    assert_eq!((env.n_states(), env.n_actions()), (13, 3));
    // (i) action 0 stays.
    for st in 0..13 {
        assert_eq!(next(env, st, 0), st);
    }
    // (ii) out-degree 2: action 1 = upper (first) edge, action 2 = lower (second).
    assert_eq!(next(env, B2, 1), C1);
    assert_eq!(next(env, B2, 2), C2);
    assert_eq!(next(env, C2, 1), D1);
    assert_eq!(next(env, C2, 2), 10);
    // (iii) an action above the out-degree stays: b1 has one edge, e none.
    assert_eq!(next(env, B1, 1), C1);
    assert_eq!(next(env, B1, 2), B1);
    assert_eq!(next(env, D1, 2), D1);
    for a in 0..3 {
        assert_eq!(next(env, E, a), E);
    }
    // Starts: agent k at b(k mod 5 + 1).
    for k in 0..10 {
        assert_eq!(env.initial(k), &[(k % 5, 1.0)]);
    }
}

/// Rewards of all agents for a joint state and action.
fn rewards(env: &dyn FactoredEnv, states: &[usize], actions: &[usize]) -> Vec<f64> {
    let mut local = Vec::new();
    (0..env.n_agents())
        .map(|i| {
            common::model::env::gather_local(env, i, states, actions, &mut local);
            env.reward(i, &local)
        })
        .collect()
}

#[test]
fn path_planning_rewards_case_by_case() {
    let s = setup("paper-path-planning");
    let env = &*s.env;
    let n = 10.0;
    // Everybody at the destination: free.
    assert_eq!(rewards(env, &[E; 10], &[1; 10]), vec![0.0; 10]);
    // Staying costs r_eps, whatever the neighbours do.
    let mut st = [B3; 10];
    st[0] = B1;
    let r = rewards(env, &st, &[0; 10]);
    assert_eq!(r[0], -0.5);
    // Agents 0 and 5 (rung neighbours) both start at b1 and take the edge b1 -> c1:
    // each is charged one collision.
    let mut states = [E; 10];
    states[0] = B1;
    states[5] = B1;
    let mut actions = [0; 10];
    actions[0] = 1;
    actions[5] = 1;
    let r = rewards(env, &states, &actions);
    assert_eq!(r[0], -0.5 - 0.5 / n);
    assert_eq!(r[5], -0.5 - 0.5 / n);
    // Same edge but not neighbours (0 and 2 are two hops apart): no charge.
    let mut states = [E; 10];
    states[0] = B2;
    states[2] = B2;
    let mut actions = [0; 10];
    actions[0] = 1;
    actions[2] = 1;
    let r = rewards(env, &states, &actions);
    assert_eq!((r[0], r[2]), (-0.5, -0.5));
    // Neighbours on different edges into the same location (b1 -> c1 and b2 -> c1): no charge.
    let mut states = [E; 10];
    states[0] = B1;
    states[1] = B2;
    let mut actions = [0; 10];
    actions[0] = 1;
    actions[1] = 1;
    let r = rewards(env, &states, &actions);
    assert_eq!((r[0], r[1]), (-0.5, -0.5));
    // A neighbour that stays where i moves from is no collision; i is never its own.
    let mut states = [E; 10];
    states[0] = B1;
    states[1] = B1;
    let mut actions = [0; 10];
    actions[0] = 1;
    let r = rewards(env, &states, &actions);
    assert_eq!((r[0], r[1]), (-0.5, -0.5));
    // Three neighbours of agent 0 (1, 4, 5) on its edge b1 -> c1: three collisions for 0.
    let mut states = [E; 10];
    let mut actions = [0; 10];
    for k in [0, 1, 4, 5] {
        states[k] = B1;
        actions[k] = 1;
    }
    let r = rewards(env, &states, &actions);
    assert!((r[0] - (-0.5 - 3.0 * 0.5 / n)).abs() < 1e-15, "{}", r[0]);
    // Agent 1's neighbours are 0, 2, 6: only 0 is on its edge.
    assert!((r[1] - (-0.5 - 0.5 / n)).abs() < 1e-15, "{}", r[1]);
}

#[test]
fn literal_variant_charges_at_the_destination() {
    let mut sp = spec("paper-path-planning");
    if let common::protocol::scenario::EnvSpec::PathPlanning(p) = &mut sp.environment {
        p.arrival_is_free = false;
    }
    let s = sp.build().unwrap();
    assert_eq!(rewards(&*s.env, &[E; 10], &[0; 10]), vec![-0.5; 10]);
}

#[test]
fn power_control_follows_remark_1() {
    let g = Graph::grid(2, 2).unwrap(); // 0-1, 0-2, 1-3, 2-3
    let p = PowerControlParams {
        p_max: 4,
        direct_gain: 1.0,
        cross_gain_low: 0.1,
        cross_gain_high: 0.3,
        gain_seed: 7,
        sigma: 0.1,
        u: 0.1,
        initial_power: 0,
    };
    let env = PowerControl::new(p, &g, 1);
    // Actions: keep, -1, +1, clipped to [0, p_max].
    assert_eq!(env.transition(0, 2, 0), &[(2, 1.0)]);
    assert_eq!(env.transition(0, 2, 1), &[(1, 1.0)]);
    assert_eq!(env.transition(0, 2, 2), &[(3, 1.0)]);
    assert_eq!(env.transition(0, 0, 1), &[(0, 1.0)]);
    assert_eq!(env.transition(0, 4, 2), &[(4, 1.0)]);
    // Gains: g_ii = 1, cross gains in [0.1, 0.3], none for non-neighbours.
    assert_eq!(env.gain(0, 0), Some(1.0));
    let g01 = env.gain(0, 1).unwrap();
    let g02 = env.gain(0, 2).unwrap();
    assert!((0.1..=0.3).contains(&g01) && (0.1..=0.3).contains(&g02));
    assert_eq!(env.gain(0, 3), None);
    // r_0 = ln(1 + p_0 g_00 / (p_1 g_01 + p_2 g_02 + sigma)) - u p_0; agent 3 does not interfere.
    let states = [3, 2, 1, 4];
    let r = rewards(&env, &states, &[0; 4]);
    let expected = (1.0 + 3.0 / (2.0 * g01 + 1.0 * g02 + 0.1)).ln() - 0.1 * 3.0;
    assert!((r[0] - expected).abs() < 1e-15, "{} vs {expected}", r[0]);
    // Actions do not enter the reward (it is on the current state).
    assert_eq!(rewards(&env, &states, &[2; 4]), r);
    // Silence: zero rate, zero cost.
    assert_eq!(rewards(&env, &[0; 4], &[0; 4]), vec![0.0; 4]);
    // A pair's gain does not depend on the graph (membership changes redraw nothing): with
    // the edge 0-3 added, every pair of before keeps its gain and the new pair has one.
    let wider = Graph::from_edges(4, &[(0, 1), (0, 2), (1, 3), (2, 3), (0, 3)]).unwrap();
    let env2 = PowerControl::new(env.params().clone(), &wider, 1);
    for i in 0..4 {
        for j in 0..4 {
            if let Some(x) = env.gain(i, j) {
                assert_eq!(env2.gain(i, j), Some(x), "g_{i}{j} changed with the graph");
            }
        }
    }
    assert!(env2.gain(0, 3).is_some_and(|x| (0.1..=0.3).contains(&x)));
}

/// Masks of valid actions (docs/FEATURES.md): the env core refuses an action outside an
/// agent's mask, naming the agent and the action, and a masked run never takes one (every
/// action of every step in the trace is valid).
#[test]
fn an_action_outside_the_mask_is_refused_and_never_taken() {
    use common::protocol::env_core::{EnvCore, EnvInput, EnvOutput};
    use common::protocol::scenario::EnvSpec;
    use common::protocol::wire::Action;
    let mut sp = dscp_tests::as_tables("tiny-line");
    let EnvSpec::Tabular(t) = &mut sp.environment else {
        unreachable!()
    };
    if t.agents.is_empty() {
        t.agents = vec![Default::default(); 3];
    }
    t.agents[1].valid_actions = Some(vec![0, 1]);
    sp.iterations = 300;
    let s = std::sync::Arc::new(sp.build().unwrap());
    assert!(!s.policy.is_valid(1, 2) && s.policy.is_valid(1, 1) && s.policy.is_valid(0, 2));
    let mut env = EnvCore::new(s.clone());
    let mut out = Vec::new();
    env.handle(EnvInput::Start(1), &mut out).unwrap();
    out.clear();
    let bad = Action {
        iteration: 1,
        step: 0,
        action: 2,
    };
    env.handle(
        EnvInput::Action {
            from: 1,
            action: bad,
        },
        &mut out,
    )
    .unwrap();
    let refused = out.iter().any(|o| {
        matches!(o, EnvOutput::Dropped { reason, .. }
            if reason.contains("action 2 of agent 1") && reason.contains("valid actions"))
    });
    assert!(refused, "the masked action was not refused: {out:?}");
    let mut sim = common::run::sim::InProcess::new(s);
    sim.env_mut().set_tracing(true);
    for _ in 0..300 {
        sim.run_iteration().unwrap();
        for step in sim.env().trace().unwrap() {
            assert_ne!(step.actions[1], 2, "agent 1 took its masked action");
        }
    }
}
