//! Agents that come and go, in process (`membership`): after every iteration, across leaves,
//! joins and edge changes, every push-sum ball satisfies its invariant,
//! (1/|B_j|) sum_{i in B_j} breve-theta^i_j = theta_j and sum_{i in B_j} p^(j)_i = |B_j|
//! (to 1e-9), on ring-100 with the localized push-sum and on the paper scenario with the
//! paper's push-sum (balls = components). Also: a scripted schedule is replayed bit-identically
//! from its recorded log, a fixed membership is today's run bit for bit, bad schedules are
//! refused naming the change, and the estimation error after each change and its recovery
//! are reported.

use common::learn::exact::Exact;
use common::protocol::estimates::{ball, EstimatesSpec};
use common::protocol::membership::{Change, EdgeChange, Join, Membership};
use common::protocol::scenario::ScenarioSpec;
use common::run::sim::InProcess;
use dscp_tests::{spec, theta_bits};
use std::sync::Arc;

/// The largest violation of the ball invariant over every member j of the current epoch:
/// (mean of breve rows - theta_j, sum of p - |B_j|).
fn invariant_error(sim: &InProcess) -> (f64, f64) {
    let s = sim.setup();
    let theta = sim.thetas();
    let (mut worst_mean, mut worst_p) = (0.0f64, 0.0f64);
    for &j in &s.members {
        let b = ball(&s.graph, s.spec.estimates, s.spec.kappa_p, j);
        let d = s.dim();
        let mut sum = vec![0.0; d];
        let mut p = 0.0;
        for &i in &b {
            let ps = sim.agents()[i].push_sum();
            let row = ps
                .breve()
                .get(j)
                .unwrap_or_else(|| panic!("agent {i} in B_{j} holds row {j}"));
            for (a, x) in sum.iter_mut().zip(row) {
                *a += x;
            }
            p += ps.weight(j).expect("a weight for a held row");
        }
        let m = b.len() as f64;
        for (a, t) in sum.iter().zip(theta.row(j)) {
            worst_mean = worst_mean.max((a / m - t).abs());
        }
        worst_p = worst_p.max((p - m).abs());
    }
    (worst_mean, worst_p)
}

/// On a ring of n: 10 replacements (agent 10k + 3 leaves, a new id n + k joins between its two
/// former neighbours) and 10 edge changes (edge (10k + 5, 10k + 6) replaced by (10k + 5,
/// 10k + 7)), spread over `iterations`.
fn ring_churn(n: usize, iterations: u64) -> Vec<Change> {
    let step = iterations / 11;
    let mut out = Vec::new();
    for k in 0..10 {
        let at = step * (k as u64 + 1);
        let gone = 10 * k + 3;
        out.push(Change {
            at,
            leave: vec![gone],
            join: vec![Join {
                id: n + k,
                edges: vec![(n + k, gone - 1), (n + k, gone + 1)],
                theta: None,
            }],
            edges: None,
        });
        out.push(Change {
            at: at + step / 2,
            edges: Some(EdgeChange {
                add: vec![(10 * k + 5, 10 * k + 7)],
                remove: vec![(10 * k + 5, 10 * k + 6)],
            }),
            ..Change::default()
        });
    }
    out
}

fn run_checking(sp: &ScenarioSpec, iterations: u64) -> InProcess {
    let setup = Arc::new(sp.build().unwrap());
    let m = sp.membership().unwrap();
    let mut sim = InProcess::with_membership(&setup, &m).unwrap();
    for t in 1..=iterations {
        sim.run_iteration().unwrap();
        let (mean, p) = invariant_error(&sim);
        assert!(
            mean < 1e-9 && p < 1e-9,
            "iteration {t}: the ball invariant is off by {mean:e} (theta) and {p:e} (p)"
        );
    }
    sim
}

#[test]
fn ring_100_local_push_sum_keeps_every_ball_invariant_across_30_changes() {
    let mut sp = spec("ring-100");
    sp.estimates = EstimatesSpec::LocalPushSum { radius: None };
    sp.iterations = 2000;
    sp.membership = ring_churn(100, 2000);
    let sim = run_checking(&sp, 2000);
    assert_eq!(sim.completed(), 2000);
    assert_eq!(sim.stats().epochs, 20);
    let s = sim.setup();
    assert_eq!(s.n_members(), 100, "10 left, 10 joined");
    assert!(!s.is_member(3) && s.is_member(109));
    // The local push-sum only touches the balls within reach of a change.
    assert!(
        sim.stats().rows_kept > 5 * sim.stats().rows_restarted,
        "{:?}",
        sim.stats()
    );
}

#[test]
fn paper_scenario_global_push_sum_keeps_every_ball_invariant() {
    let mut sp = spec("paper-path-planning");
    sp.iterations = 600;
    sp.membership = dscp_tests::paper_churn([100, 250, 400, 500]);
    let sim = run_checking(&sp, 600);
    assert_eq!(sim.setup().n_members(), 11);
    let j = Exact::new(sim.setup().problem())
        .evaluate(&sim.thetas(), false)
        .objective;
    assert!(j.is_finite());
}

/// Power control (Remark 1, a 4 x 4 grid) across a leave, a join of a new link and an edge
/// change: every ball's invariant after every iteration, and exact J per epoch.
#[test]
fn power_control_runs_across_membership_changes() {
    let mut sp = spec("power-control");
    sp.iterations = 300;
    sp.membership = vec![
        Change {
            at: 80,
            leave: vec![5],
            ..Change::default()
        },
        Change {
            at: 150,
            join: vec![Join {
                id: 16,
                edges: vec![(16, 4), (16, 6)],
                theta: None,
            }],
            ..Change::default()
        },
        Change {
            at: 220,
            edges: Some(EdgeChange {
                add: vec![(3, 12)],
                remove: vec![(2, 3)],
            }),
            ..Change::default()
        },
    ];
    let sim = run_checking(&sp, 300);
    assert_eq!(sim.setup().n_members(), 16);
    let ev = Exact::new(sim.setup().problem()).evaluate(&sim.thetas(), true);
    assert!(ev.objective.is_finite() && ev.gradient.unwrap().norm().is_finite());
}

#[test]
fn a_scripted_run_replays_bit_identically_from_its_recorded_log() {
    let mut sp = spec("ring-20");
    sp.estimates = EstimatesSpec::LocalPushSum { radius: None };
    sp.iterations = 300;
    sp.membership = ring_churn(20, 300).into_iter().take(4).collect();
    let setup = Arc::new(sp.build().unwrap());
    let scripted = sp.membership().unwrap();
    let mut a = InProcess::with_membership(&setup, &scripted).unwrap();
    a.run_to(300).unwrap();
    // The log as `dscp run` writes it, read back into a spec without the schedule.
    let log = Membership::from_jsonl(&scripted.to_jsonl(), "membership.jsonl").unwrap();
    assert_eq!(log, scripted);
    let mut b = InProcess::with_membership(&setup, &log).unwrap();
    b.run_to(300).unwrap();
    assert_eq!(theta_bits(&a), theta_bits(&b));
}

/// An id beyond the universe that joins later changes nothing before it joins: the universe
/// can grow mid-run (a live join of a new id) and the replay of the log, built over the
/// larger universe from iteration 1, is the same run. (The collision charge w_c / N uses the
/// scenario's N and the Monte Carlo J sums over members only, so no non-member is read.)
#[test]
fn a_later_join_beyond_the_universe_changes_nothing_before_it() {
    let mut sp = spec("ring-20");
    sp.estimates = EstimatesSpec::LocalPushSum { radius: None };
    sp.membership = ring_churn(20, 300).into_iter().take(4).collect();
    let run = |sp: &ScenarioSpec| {
        let setup = Arc::new(sp.build().unwrap());
        let mut sim = InProcess::with_membership(&setup, &sp.membership().unwrap()).unwrap();
        let mut returns = Vec::new();
        for _ in 1..200 {
            sim.run_iteration().unwrap();
            returns.push(sim.env().last_return().unwrap().to_bits());
        }
        let th = sim.thetas();
        let rows: Vec<u64> = (0..22)
            .flat_map(|i| th.row(i).iter().map(|x| x.to_bits()).collect::<Vec<_>>())
            .collect();
        (sim.setup().n(), rows, returns)
    };
    let a = run(&sp);
    sp.membership.push(Change {
        at: 200,
        join: vec![Join {
            id: 60,
            edges: vec![(60, 0), (60, 10)],
            theta: None,
        }],
        ..Change::default()
    });
    let b = run(&sp);
    assert_eq!((a.0, b.0), (22, 61), "the universes");
    assert!(a.1 == b.1, "theta after iteration 199 differs");
    assert!(
        a.2 == b.2,
        "the Monte Carlo returns of iterations 1..199 differ"
    );
}

/// A checkpoint written before a live join (under the run's own universe of 10, the paper's
/// push-sum over a connected graph: one p) restores under the epochs rebuilt after the
/// decision (a universe of 11 in which the new id is isolated until it joins: the push-sum of
/// one component, a p per ball) as exactly the state of the replay built over the larger
/// universe from the start. An agent that had begun the iteration the join redoes goes back
/// to this checkpoint (CI caught every agent refusing it: "expected 10 weights").
#[test]
fn a_checkpoint_from_before_a_join_restores_under_the_epochs_after_it() {
    let sp = spec("paper-path-planning");
    let setup = Arc::new(sp.build().unwrap());
    let mut before = InProcess::new(setup.clone());
    before.run_to(26).unwrap();
    let mut joined = sp.clone();
    joined.membership.push(Change {
        at: 27,
        join: vec![Join {
            id: 10,
            edges: vec![(3, 10), (7, 10)],
            theta: None,
        }],
        ..Change::default()
    });
    let with_join = Arc::new(joined.build().unwrap());
    let m = joined.membership().unwrap();
    let epochs = common::protocol::epochs::EpochSetups::new(with_join.clone(), &m).unwrap();
    let mut replay = InProcess::with_membership(&with_join, &m).unwrap();
    replay.run_to(26).unwrap();
    let strip = |mut c: common::protocol::agent::AgentCheckpoint| {
        c.scenario_hash.clear();
        c
    };
    for (c, r) in before.checkpoints().into_iter().zip(replay.checkpoints()) {
        let id = c.id;
        let core = common::protocol::agent::AgentCore::restore(epochs.at(26).clone(), c)
            .unwrap_or_else(|e| panic!("agent {id}: {e}"));
        assert_eq!(
            strip(core.checkpoint()),
            strip(r),
            "agent {id}: restored state differs from the replay's"
        );
    }
}

/// theta_t of an evaluation point at which an agent joins (the truth of its estimation
/// error, `InProcess::thetas_at_next`) holds the joiner's initial theta, as the deployed
/// agent reports it: with a step of 1e-300 no theta moves in iteration t, so theta_{t+1}
/// (read after it) is theta_t. (`dscp run` read the joiner's row before its core existed, 0,
/// and its replay of a join at a monitor point differed from the deployment's metrics.csv.)
#[test]
fn theta_at_the_start_of_a_join_iteration_holds_the_joiners_initial_theta() {
    let mut sp = spec("paper-path-planning");
    sp.step_size = common::learn::schedule::StepSize::Constant { value: 1e-300 };
    let d = sp.build().unwrap().dim();
    let theta: Vec<f64> = (0..d).map(|k| 0.01 * (k % 7) as f64 - 0.02).collect();
    sp.membership.push(Change {
        at: 20,
        join: vec![Join {
            id: 10,
            edges: vec![(3, 10), (7, 10)],
            theta: Some(theta.clone()),
        }],
        ..Change::default()
    });
    let setup = Arc::new(sp.build().unwrap());
    let mut sim = InProcess::with_membership(&setup, &sp.membership().unwrap()).unwrap();
    sim.run_to(19).unwrap();
    let (stale, at_next) = (sim.thetas(), sim.thetas_at_next());
    sim.run_iteration().unwrap();
    let after = sim.thetas();
    assert_eq!(at_next.row(10), &theta[..]);
    let gap = |a: &common::model::params::Params| {
        a.as_slice()
            .iter()
            .zip(after.as_slice())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    };
    assert!(
        gap(&at_next) < 1e-100,
        "theta_20 vs theta_21: {}",
        gap(&at_next)
    );
    assert!(
        gap(&stale) > 1e-3,
        "the joiner's row before the boundary should be 0"
    );
}

#[test]
fn a_fixed_membership_is_todays_run_bit_for_bit() {
    let sp = spec("paper-path-planning");
    let s = Arc::new(sp.build().unwrap());
    let mut a = InProcess::new(s.clone());
    a.run_to(200).unwrap();
    let mut b = InProcess::with_membership(&s, &Membership::fixed(&s.graph)).unwrap();
    b.run_to(200).unwrap();
    assert_eq!(theta_bits(&a), theta_bits(&b));
}

#[test]
fn bad_schedules_are_refused_naming_the_change() {
    let base = spec("ring-20");
    let cases: Vec<(Vec<Change>, &str)> = vec![
        (
            vec![Change {
                at: 10,
                leave: vec![25],
                ..Change::default()
            }],
            "`membership[0].leave[0]`: agent 25 is not a member",
        ),
        (
            vec![Change {
                at: 10,
                join: vec![Join {
                    id: 3,
                    edges: vec![(3, 4)],
                    theta: None,
                }],
                ..Change::default()
            }],
            "`membership[0].join[0]`: agent 3 is already a member",
        ),
        (
            vec![Change {
                at: 10,
                join: vec![Join {
                    id: 30,
                    edges: vec![(30, 31)],
                    theta: None,
                }],
                ..Change::default()
            }],
            "names agent 31, which is not a member",
        ),
        (
            vec![
                Change {
                    at: 10,
                    leave: vec![1],
                    ..Change::default()
                },
                Change {
                    at: 5,
                    leave: vec![2],
                    ..Change::default()
                },
            ],
            "`membership[1].at`: iteration 5 is not after",
        ),
        (
            vec![Change {
                at: 10,
                edges: Some(EdgeChange {
                    add: vec![],
                    remove: vec![(0, 5)],
                }),
                ..Change::default()
            }],
            "`membership[0].edges.remove[0]`: edge (0, 5) is not in the graph",
        ),
    ];
    for (changes, expected) in cases {
        let mut sp = base.clone();
        sp.membership = changes;
        let e = sp.build().err().expect("refused").to_string();
        assert!(e.contains(expected), "expected `{expected}` in: {e}");
    }
    let e = Membership::from_jsonl(
        "{\"first\": 2, \"members\": [0], \"edges\": []}\n",
        "m.jsonl",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("m.jsonl line 1") && e.contains("iteration 1"),
        "{e}"
    );
}

/// Reported, not asserted beyond recovery: the estimation error over the used pairs just
/// before each replacement, right after it, and how many iterations it takes to come back
/// within 1.5x of the level before (ring-100, localized push-sum).
#[test]
fn estimation_error_after_each_change_and_its_recovery() {
    let mut sp = spec("ring-100");
    sp.estimates = EstimatesSpec::LocalPushSum { radius: None };
    sp.iterations = 2000;
    sp.membership = ring_churn(100, 2000);
    let setup = Arc::new(sp.build().unwrap());
    let m = sp.membership().unwrap();
    let changes: Vec<u64> = sp
        .membership
        .iter()
        .filter(|c| !c.leave.is_empty())
        .map(|c| c.at)
        .collect();
    let mut sim = InProcess::with_membership(&setup, &m).unwrap();
    let mut errors = vec![0.0; 2001];
    for t in 1..=2000u64 {
        let before = sim.thetas();
        sim.run_iteration().unwrap();
        errors[t as usize] = sim.estimation_error(&before).used;
    }
    println!("change at | error before | right after | iterations to within 1.5x");
    for &at in &changes {
        let before = errors[at as usize - 1];
        let after = errors[at as usize];
        let back = (at..=2000)
            .find(|&t| errors[t as usize] <= 1.5 * before.max(1e-12))
            .map(|t| t - at);
        println!("{at} | {before:.3e} | {after:.3e} | {back:?}");
        assert!(
            back.is_some(),
            "the estimation error after the change at {at} never recovered"
        );
    }
}

/// An eviction decided at an earlier boundary than a join decided before it (the join at the
/// end of episode 53, from 54; then agent 3's eviction redoes iteration 53, because its
/// neighbours still waited for its messages of 53): the join is made again after the eviction,
/// with the theta it brought and without edges to the evicted agent; a joiner evicted before
/// its join takes effect drops the join; an eviction at the join's own boundary keeps the
/// joiner's theta. (The nemesis found the env-server stuck for want of agent 3's messages of
/// 53: the join's boundary was taken for the eviction's.)
#[test]
fn an_eviction_before_a_join_decided_earlier_makes_the_join_again_after_it() {
    use common::protocol::membership::Decision;
    let sp = spec("paper-path-planning");
    let graph = sp.build().unwrap().graph.clone();
    let theta = vec![0.5; 3];
    let join = Decision {
        gen: 1,
        at: 54,
        leave: vec![],
        join: vec![Join {
            id: 10,
            edges: vec![(2, 10), (3, 10), (6, 10)],
            theta: Some(theta.clone()),
        }],
        edges: None,
        cause: "agent 10 joined".into(),
        requested: true,
    };
    let evict = |id: usize, at: u64| Decision {
        gen: 2,
        at,
        leave: vec![id],
        join: vec![],
        edges: None,
        cause: format!("evicted [{id}]"),
        requested: false,
    };
    let m = Membership::decided(&graph, &[], &[join.clone(), evict(3, 53)]).unwrap();
    let e: Vec<_> = m
        .epochs()
        .iter()
        .map(|e| (e.first, e.members.clone()))
        .collect();
    let without_3: Vec<usize> = (0..10).filter(|&i| i != 3).collect();
    let with_10: Vec<usize> = without_3.iter().copied().chain([10]).collect();
    assert_eq!(
        e,
        vec![
            (1, (0..10).collect()),
            (53, without_3.clone()),
            (54, with_10)
        ]
    );
    let last = m.epochs().last().unwrap();
    assert_eq!(
        last.start_theta.get(&10),
        Some(&theta),
        "the joiner's theta"
    );
    assert!(last.edges.contains(&(2, 10)) && last.edges.contains(&(6, 10)));
    assert!(!last.edges.iter().any(|&(a, b)| a == 3 || b == 3));
    // The joiner itself evicted while iteration 53 is redone: no join left.
    let m = Membership::decided(&graph, &[], &[join.clone(), evict(10, 53)]).unwrap();
    assert_eq!(m.universe(), 10);
    assert!(m.epochs().iter().all(|e| !e.is_member(10)));
    // Evicted at its own first iteration: the joiner stays, with its theta.
    let m = Membership::decided(&graph, &[], &[join, evict(3, 54)]).unwrap();
    let last = m.epochs().last().unwrap();
    assert_eq!(
        (last.first, last.is_member(10), last.is_member(3)),
        (54, true, false)
    );
    assert_eq!(last.start_theta.get(&10), Some(&theta));
}

/// A run with changes resumed from its checkpoints (`InProcess::restore_with_epochs`, what
/// `dscp run --resume` does) at every kind of point: before the leave, while the leaver is
/// out, just before the join's boundary, on it, after the edge change and after the
/// comeback: the final theta bit-identical to the uninterrupted run.
#[test]
fn a_run_with_changes_resumed_from_its_checkpoints_is_bit_identical() {
    let mut sp = spec("paper-path-planning");
    sp.iterations = 100;
    sp.membership = dscp_tests::paper_churn([16, 32, 48, 64]);
    let base = Arc::new(sp.build().unwrap());
    let m = sp.membership().unwrap();
    let epochs = common::protocol::epochs::EpochSetups::new(base.clone(), &m).unwrap();
    let mut whole = InProcess::with_epochs(&epochs);
    whole.run_to(100).unwrap();
    let want = theta_bits(&whole);
    for at in [0, 10, 16, 20, 31, 32, 50, 70] {
        let mut first = InProcess::with_epochs(&epochs);
        first.run_to(at).unwrap();
        let mut resumed = InProcess::restore_with_epochs(&epochs, at, first.checkpoints()).unwrap();
        resumed.run_to(100).unwrap();
        assert!(
            theta_bits(&resumed) == want,
            "resumed after iteration {at}: the final theta differs"
        );
    }
    // A checkpoint of the wrong iteration for an agent is refused by name.
    let mut first = InProcess::with_epochs(&epochs);
    first.run_to(20).unwrap();
    let mut cps = first.checkpoints();
    cps[4].completed = 20;
    let e = InProcess::restore_with_epochs(&epochs, 20, cps)
        .err()
        .unwrap();
    assert!(e.contains("agent 4") && e.contains("15"), "{e}");
}

/// `dscp run --resume` of a run with changes (refused until 2026-12-24): SIGKILLed after a
/// checkpoint past the leave (at 300; the join comes at 600), resumed, the same final theta
/// and metrics as the uninterrupted run; resumed with another schedule, refused by name.
#[test]
fn dscp_run_resumes_a_run_with_changes() {
    let dir = dscp_tests::deploy::temp_dir("resume-changes");
    let mut sp = spec("paper-path-planning");
    sp.iterations = 1500;
    sp.membership = dscp_tests::paper_churn([300, 600, 900, 1200]);
    let file = dir.join("churn.json");
    std::fs::write(&file, sp.to_json_pretty()).unwrap();
    let run = |out: &str, resume: bool| {
        let mut c = std::process::Command::new(dscp_tests::deploy::bin_dir().join("dscp"));
        c.arg("run")
            .arg(&file)
            .args(["--eval-every", "50", "--out"])
            .arg(dir.join(out))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped());
        if resume {
            c.arg("--resume");
        }
        c
    };
    assert!(run("whole", false).status().unwrap().success());
    let mut first = run("killed", false).spawn().unwrap();
    let cp = dir.join("killed/checkpoint.json");
    let completed = || -> u64 {
        std::fs::read_to_string(&cp)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["completed"].as_u64())
            .unwrap_or(0)
    };
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while completed() < 400 && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    first.kill().unwrap();
    first.wait().unwrap();
    let at = completed();
    println!("killed after the checkpoint of iteration {at}");
    let out = run("killed", true).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let whole = dir.join("whole");
    let killed = dir.join("killed");
    assert!(
        dscp_tests::deploy::final_theta_bits(&whole)
            == dscp_tests::deploy::final_theta_bits(&killed),
        "resumed after {at}: the final theta differs"
    );
    assert_eq!(
        dscp_tests::deploy::metrics_rows(&whole),
        dscp_tests::deploy::metrics_rows(&killed)
    );
    // Another schedule for the same run folder is refused.
    let other = dir.join("other.jsonl");
    std::fs::write(
        &other,
        Membership::fixed(&sp.build().unwrap().graph).to_jsonl(),
    )
    .unwrap();
    let out = run("killed", true)
        .arg("--membership")
        .arg(&other)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && e.contains("is not the membership of this run's start"),
        "{e}"
    );
}

/// Crashes under a membership schedule, in process: an agent that stays, the env-server, a
/// joiner and an agent that leaves later are each killed at seeded random points (half under
/// lost, copied and delayed messages) and restart as their processes would, restored under
/// the epoch of their last completed iteration and switched at each boundary since (a joiner
/// that had completed nothing joins again); every survivor's theta ends bit-identical to the
/// clean run's.
#[test]
fn crashes_under_a_membership_schedule_restart_bit_identically() {
    use common::model::rng::{stream, Who};
    use common::protocol::wire::Peer;
    use common::run::sim::{Crash, Faults};
    use rand::Rng;
    let mut sp = spec("ring-20-churn");
    for (c, at) in sp.membership.iter_mut().zip([8, 16, 22, 28]) {
        c.at = at;
    }
    sp.iterations = 36;
    let setup = Arc::new(sp.build().unwrap());
    let m = sp.membership().unwrap();
    let mut clean = InProcess::with_membership(&setup, &m).unwrap();
    clean.run_to(36).unwrap();
    let reference = theta_bits(&clean);
    let messages = clean.stats().messages;
    let mut failed = Vec::new();
    for case in 0..24u64 {
        let mut r = stream(case, Who::Graph, 5);
        // 0 stays; 7 leaves at 16; 20 joins at 8; 21 joins at 28.
        let who = [
            Peer::Agent(0),
            Peer::Env,
            Peer::Agent(20),
            Peer::Agent(7),
            Peer::Agent(21),
        ][case as usize % 5];
        let at = r.random_range(1..messages);
        let mut sim = InProcess::with_membership(&setup, &m).unwrap();
        if case % 2 == 1 {
            sim.set_faults(Faults {
                drop: 0.02,
                duplicate: 0.02,
                delay: 0.05,
                seed: case,
            });
        }
        sim.set_crashes(vec![Crash {
            after_messages: at,
            who,
        }]);
        match sim.run_to(36) {
            Err(e) => failed.push(format!("{who:?} at message {at}: {e}")),
            Ok(()) if sim.stats().restarts != 1 => {
                failed.push(format!("{who:?} at message {at}: no crash happened"))
            }
            Ok(()) if theta_bits(&sim) != reference => {
                failed.push(format!("{who:?} at message {at}: the result differs"))
            }
            Ok(()) => {}
        }
    }
    assert!(
        failed.is_empty(),
        "{} of 24 failed: {failed:#?}",
        failed.len()
    );
}
