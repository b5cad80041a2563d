//! The localized push-sum against the paper's on ring-100 (kappa_p = 2, 3 seeds each,
//! 1,000 iterations): the global push-sum mixes slowly around a ring of 100, the local one
//! only around paths of 2 kappa_p + 1 = 5 hops each way. The local variant must reach at least
//! the global one's J within the seed spread, with smaller estimation errors on the pairs
//! agents use. Also: the scenario field is validated, naming it.

use common::learn::exact::Exact;
use common::protocol::estimates::EstimatesSpec;
use common::protocol::scenario::ScenarioSpec;
use common::run::sim::InProcess;
use dscp_tests::spec;
use std::sync::Arc;

struct Outcome {
    j: f64,
    /// Estimation error over the pairs held, and over j in N^{2 kappa_p}_i, at the end.
    held: f64,
    used: f64,
}

fn run(mut sp: ScenarioSpec, seed: u64, iterations: u64) -> Outcome {
    sp.seed = seed;
    sp.iterations = iterations;
    let s = Arc::new(sp.build().unwrap());
    let mut sim = InProcess::new(s.clone());
    sim.run_to(iterations - 1).unwrap();
    let before = sim.thetas();
    sim.run_iteration().unwrap();
    let err = sim.estimation_error(&before);
    let j = Exact::new(s.problem())
        .evaluate(&sim.thetas(), false)
        .objective;
    Outcome {
        j,
        held: err.held,
        used: err.used,
    }
}

#[test]
fn on_ring_100_the_local_push_sum_learns_at_least_as_well_as_the_global_one() {
    // 1,000 iterations (2,000 took 53 s of both cores; measured with `dscp run`, seeds 1-3:
    // J global -2.5499 +- spread 0.0037, local -2.5490; used-pair error 0.43 against 0.005).
    let iterations = 1000;
    // Three seeds (five took 35 s beside the other tests). The J check allows the seeds'
    // spread; the error check has a wide margin (docs/SCALING.md, 5 seeds: used-pair error
    // 0.0058 against 0.40).
    let seeds: Vec<u64> = (1..=3).collect();
    let global = spec("ring-100");
    let mut local = global.clone();
    local.estimates = EstimatesSpec::LocalPushSum { radius: None };
    // Two workers (the machine has 2 cores), one (variant, seed) each at a time.
    let jobs: Vec<(bool, u64)> = seeds
        .iter()
        .flat_map(|&s| [(false, s), (true, s)])
        .collect();
    let results = std::sync::Mutex::new(Vec::new());
    let next = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|scope| {
        for _ in 0..2 {
            scope.spawn(|| loop {
                let k = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                let Some(&(is_local, seed)) = jobs.get(k) else {
                    return;
                };
                let sp = if is_local {
                    local.clone()
                } else {
                    global.clone()
                };
                let o = run(sp, seed, iterations);
                results.lock().unwrap().push((is_local, seed, o));
            });
        }
    });
    let results = results.into_inner().unwrap();
    let pick = |want: bool| -> Vec<&Outcome> {
        let mut v: Vec<_> = results.iter().filter(|r| r.0 == want).collect();
        v.sort_by_key(|r| r.1);
        v.into_iter().map(|r| &r.2).collect()
    };
    let (g, l) = (pick(false), pick(true));
    let mean = |v: &[&Outcome], f: fn(&Outcome) -> f64| {
        v.iter().map(|o| f(o)).sum::<f64>() / v.len() as f64
    };
    let spread = |v: &[&Outcome]| {
        let js: Vec<f64> = v.iter().map(|o| o.j).collect();
        js.iter().cloned().fold(f64::MIN, f64::max) - js.iter().cloned().fold(f64::MAX, f64::min)
    };
    for (name, v) in [("global", &g), ("local", &l)] {
        println!(
            "ring-100, {name}: J per seed {:?}; mean {:.4}, spread {:.4}; estimation error: used pairs {:.4}, held pairs {:.4}",
            v.iter().map(|o| (o.j * 1e4).round() / 1e4).collect::<Vec<_>>(),
            mean(v, |o| o.j),
            spread(v),
            mean(v, |o| o.used),
            mean(v, |o| o.held),
        );
    }
    let (jg, jl) = (mean(&g, |o| o.j), mean(&l, |o| o.j));
    let tolerance = spread(&g).max(spread(&l));
    assert!(
        jl >= jg - tolerance,
        "local mean J {jl} below global {jg} by more than the seed spread {tolerance}"
    );
    // The local balls mix faster: smaller error on the pairs the updates read.
    assert!(
        mean(&l, |o| o.used) < mean(&g, |o| o.used),
        "local used-pair error {} not below global {}",
        mean(&l, |o| o.used),
        mean(&g, |o| o.used)
    );
}

#[test]
fn the_estimates_field_is_validated_naming_it() {
    let mut sp = spec("ring-20");
    sp.estimates = EstimatesSpec::LocalPushSum { radius: Some(3) };
    let e = sp
        .build()
        .err()
        .expect("R = 3 < 2 kappa_p = 4 is refused")
        .to_string();
    assert!(
        e.contains("estimates.radius") && e.contains("2 kappa_p = 4"),
        "{e}"
    );
    let text = std::fs::read_to_string(dscp_tests::scenario_path("ring-20"))
        .unwrap()
        .replacen("{", "{\"estimates\": {\"kind\": \"local\"},", 1);
    let e = ScenarioSpec::from_json(&text)
        .expect_err("unknown kind")
        .to_string();
    assert!(
        e.contains("estimates") && e.contains("local_push_sum"),
        "{e}"
    );
    // The paper's push-sum stays the default and keeps the scenario hash.
    let sp = spec("paper-path-planning");
    let mut explicit = sp.clone();
    explicit.estimates = EstimatesSpec::PushSum;
    assert_eq!(sp.build().unwrap().hash, explicit.build().unwrap().hash);
    assert!(!serde_json::to_string(&sp).unwrap().contains("estimates"));
}
