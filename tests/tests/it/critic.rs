//! The learned critic and lambda-returns (issue 33; common/src/learn/critic.rs): lambda = 1
//! is the every-step estimator bit for bit (sampler and agent core), a critic run is
//! deterministic through JSON, crashes, lost messages and a resume from checkpoints, the
//! deployment is bit-identical to the in-process run, and bad settings are refused by field.

use common::learn::critic::{Critic, CriticSpec};
use common::learn::estimator::{EstimatorLaw, GradientEstimator, Sampler};
use common::learn::q_baseline::{Baseline, QBaseline};
use common::model::params::Params;
use common::model::rng::{stream, Who};
use common::protocol::agent::AgentCheckpoint;
use common::protocol::scenario::ScenarioSpec;
use common::protocol::wire::Peer;
use common::run::sim::{Crash, Faults, InProcess, Transport};
use dscp_tests::deploy::{
    agent, common_args, env_server, expect_success, final_theta_bits, free_port, serial, temp_dir,
};
use dscp_tests::{clean_run as run, scenario_path, spec, theta_bits};
use std::sync::Arc;
use std::time::Duration;

fn critic_spec(lambda: f64, rate: f64) -> ScenarioSpec {
    let mut sp = spec("paper-path-planning");
    sp.gradient_estimator = GradientEstimator::EveryStep;
    sp.q_baseline = QBaseline::StateValues { rate: 0.01 };
    sp.optimizer = common::learn::optimizer::Optimizer::adam();
    sp.step_size = common::learn::schedule::StepSize::Constant { value: 0.01 };
    sp.critic = Some(CriticSpec { lambda, rate });
    sp
}

/// The sampler with critics at lambda = 1 draws the every-step estimates exactly (the same
/// stream, the same baselines), so the unbiasedness tests of the every-step estimator cover
/// it; at lambda = 0.5 the estimates differ once the critics have learnt.
#[test]
fn lambda_one_is_the_every_step_estimator_bit_for_bit() {
    let sp = critic_spec(1.0, 0.05);
    let setup = sp.build().unwrap();
    let (n, d) = (setup.n(), setup.dim());
    let theta = Params::uniform(n, d, 1.5, &mut stream(3, Who::Graph, 99));
    let sampler = Sampler::of(setup.problem());
    let law = EstimatorLaw::paper(setup.gamma());
    let kind = QBaseline::StateValues { rate: 0.01 };
    let fresh = || -> Vec<Baseline> {
        (0..n)
            .map(|i| Baseline::new(kind, setup.baseline_shape(i)))
            .collect()
    };
    let critics = |lambda| -> Vec<Critic> {
        (0..n)
            .map(|l| {
                let spec = CriticSpec { lambda, rate: 0.05 };
                Critic::new(
                    spec,
                    l,
                    setup.policy.features().clone(),
                    setup.policy.n_actions(),
                )
            })
            .collect()
    };
    let (mut b1, mut b2, mut b3) = (fresh(), fresh(), fresh());
    let (mut c1, mut c3) = (critics(1.0), critics(0.5));
    let (mut r1, mut r2, mut r3) = (
        stream(9, Who::Env, 1),
        stream(9, Who::Env, 1),
        stream(9, Who::Env, 1),
    );
    let mut differ = 0;
    for _ in 0..300 {
        let with = sampler.critic_gradients(
            &theta,
            law,
            &mut |i, q, sn, sc, terms, h| b1[i].take_every_step_terms(q, sn, sc, terms, h.t2),
            &mut c1,
            true,
            &mut r1,
        );
        let without = sampler.every_step_gradients(
            &theta,
            law,
            &mut |i, q, sn, sc, rewards, h| b2[i].take_every_step(q, sn, sc, rewards, h.t2),
            &mut r2,
        );
        let bits = |g: &[f64]| g.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&with), bits(&without));
        let half = sampler.critic_gradients(
            &theta,
            law,
            &mut |i, q, sn, sc, terms, h| b3[i].take_every_step_terms(q, sn, sc, terms, h.t2),
            &mut c3,
            true,
            &mut r3,
        );
        differ += (bits(&half) != bits(&with)) as u32;
    }
    assert!(
        differ > 250,
        "lambda = 0.5 differed in only {differ} of 300"
    );
    assert!(
        c1[0].durable().values.iter().any(|&v| v != 0.0),
        "the critic learnt"
    );
}

/// In the agent core: lambda = 1 leaves every theta bit as without a critic (the critic
/// learns, and is checkpointed, but Q-hat is eq. 16's); lambda = 0.5 changes the run.
#[test]
fn an_agent_core_critic_at_lambda_one_leaves_the_run_unchanged() {
    let with = Arc::new(critic_spec(1.0, 0.05).build().unwrap());
    let mut sp = critic_spec(1.0, 0.05);
    sp.critic = None;
    let without = Arc::new(sp.build().unwrap());
    let a = run(&with, 60);
    assert_eq!(theta_bits(&a), theta_bits(&run(&without, 60)));
    let c = &a.checkpoints()[3];
    let critic = c.critic.as_ref().expect("the critic is checkpointed");
    assert!(critic.values.iter().any(|&v| v != 0.0), "q_3 learnt");
    let half = Arc::new(critic_spec(0.5, 0.05).build().unwrap());
    assert_ne!(theta_bits(&run(&half, 60)), theta_bits(&a));
}

/// lambda = 0.5: through JSON, a resume from checkpoints (the critics' tables in them), and
/// crashes under lost, duplicated and delayed messages, the run ends bit-identical.
#[test]
fn a_critic_run_is_deterministic_through_json_resume_and_crashes() {
    let s = Arc::new(critic_spec(0.5, 0.05).build().unwrap());
    let full = run(&s, 80);
    let reference = theta_bits(&full);
    let mut json = InProcess::new(s.clone());
    json.set_transport(Transport::Json);
    json.run_to(80).unwrap();
    assert_eq!(theta_bits(&json), reference, "through JSON");
    let first = run(&s, 33);
    let saved = serde_json::to_string(&first.checkpoints()).unwrap();
    assert!(saved.contains("\"critic\""), "no critic in the checkpoint");
    let restored: Vec<AgentCheckpoint> = serde_json::from_str(&saved).unwrap();
    let mut resumed = InProcess::restore(s.clone(), restored).unwrap();
    resumed.run_to(80).unwrap();
    assert_eq!(theta_bits(&resumed), reference, "resumed at 33");
    let messages = full.stats().messages;
    for (k, who) in [Peer::Agent(4), Peer::Env, Peer::Agent(9)]
        .into_iter()
        .enumerate()
    {
        let mut sim = InProcess::new(s.clone());
        sim.set_faults(Faults {
            drop: 0.02,
            duplicate: 0.02,
            delay: 0.05,
            seed: k as u64,
        });
        sim.set_crashes(vec![Crash {
            after_messages: messages / 3 * (k as u64 + 1) / 2,
            who,
        }]);
        sim.run_to(80).unwrap();
        assert_eq!(sim.stats().restarts, 1, "{who:?}");
        assert_eq!(theta_bits(&sim), reference, "{who:?} crashed");
    }
}

/// A checkpoint with or without a critic that the scenario does not have is refused by field.
#[test]
fn bad_critic_settings_and_checkpoints_are_refused_by_field() {
    let mut sp = critic_spec(1.5, 0.05);
    let e = sp.clone().build().err().unwrap().to_string();
    assert!(e.contains("critic.lambda") && e.contains("[0, 1]"), "{e}");
    sp.critic = Some(CriticSpec {
        lambda: 0.5,
        rate: 0.0,
    });
    let e = sp.clone().build().err().unwrap().to_string();
    assert!(e.contains("critic.rate"), "{e}");
    sp.critic = Some(CriticSpec {
        lambda: 0.5,
        rate: 0.1,
    });
    sp.gradient_estimator = GradientEstimator::Paper;
    let e = sp.clone().build().err().unwrap().to_string();
    assert!(e.contains("`critic`") && e.contains("every_step"), "{e}");
    let with = Arc::new(critic_spec(0.5, 0.05).build().unwrap());
    let mut c = run(&with, 2).checkpoints().remove(0);
    let mut bad = c.clone();
    bad.critic.as_mut().unwrap().values.pop();
    let e = InProcess::restore(with.clone(), vec![bad]).err().unwrap();
    assert!(e.contains("core.critic"), "{e}");
    c.critic = None;
    let e = InProcess::restore(with, vec![c]).err().unwrap();
    assert!(e.contains("core.critic") && e.contains("missing"), "{e}");
}

/// The deployment of a lambda = 0.5 run (the critics' values relayed beside the rewards) ends
/// bit-identical to the in-process run.
#[test]
fn a_critic_deployment_is_bit_identical_to_in_process() {
    let _one = serial();
    let flags = [
        "--gradient-estimator",
        "every_step",
        "--q-baseline",
        "state_values:0.01",
        "--optimizer",
        "adam",
        "--step-size",
        "constant:0.01",
        "--critic",
        "0.5:0.05",
        "--iterations",
        "100",
    ];
    let dir = temp_dir("ident-critic");
    let port = free_port();
    let common = common_args(
        &scenario_path("paper-path-planning"),
        "ident-critic",
        &flags,
    );
    let mut procs = vec![env_server(&dir, &common, port, &["--monitor-every", "50"])];
    for i in 0..spec("paper-path-planning").build().unwrap().n() {
        procs.push(agent(&dir, &common, port, i, &[]));
    }
    expect_success(&mut procs, Duration::from_secs(240));
    let mut sp = critic_spec(0.5, 0.05);
    sp.iterations = 100;
    let sim = run(&Arc::new(sp.build().unwrap()), 100);
    assert!(
        final_theta_bits(&dir.join("results")) == theta_bits(&sim),
        "the critic deployment differs from the in-process run"
    );
}
