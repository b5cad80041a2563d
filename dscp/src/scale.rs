//! `dscp scale`: how the in-process runner scales with N, for the paper's global push-sum and
//! the localized one, on a ring and on a random geometric graph of mean degree about 4
//! (kappa_p = 2, kappa_r = 1, the paper map). Each case runs in a child process of its own,
//! so that its peak RSS (VmHWM) is its own.
//!
//! Printed per case: setup time (graph, scopes, layouts), iterations/s, microseconds per
//! agent-iteration (wall / (iterations N)), peak RSS, push-sum state per agent (bytes of
//! breve-theta, theta-hat, the mix sum and p, mean over agents) and bytes per mix message
//! (the JSON of the `NeighbourMsg` as published, without the envelope; mean over up to 200
//! directed edges); and the work per agent-iteration, which does not depend on the machine's
//! load: messages delivered, and allocations made (by the counting allocator of this binary).
//!
//! With `--repeats K` each case runs K times in a row; the run of median time is printed,
//! with the range of the K times (on a shared machine single runs vary by 10-20%).

use clap::Args;
use common::protocol::estimates::EstimatesSpec;
use common::protocol::scenario::{GraphSpec, ScenarioSpec};
use common::protocol::wire::NeighbourMsg;
use common::run::sim::InProcess;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

#[derive(Args)]
pub struct ScaleArgs {
    /// Run one case in this process and print its figures as JSON (used by the parent).
    #[arg(long)]
    case: Option<String>,
    /// The scenario whose environment and parameters are used (its graph is replaced).
    #[arg(long, default_value = "scenarios/ring-100.json")]
    scenario: PathBuf,
    /// Agent counts.
    #[arg(long, value_delimiter = ',', default_value = "100,1000,10000")]
    n: Vec<usize>,
    /// Each case runs iterations until this many seconds have passed (at least 2).
    #[arg(long, default_value_t = 4.0)]
    seconds: f64,
    /// The global push-sum is skipped above this N (its state is 3 N^2 d floats).
    #[arg(long, default_value_t = 1000)]
    max_global_n: usize,
    /// Runs of each case; the run of median time is printed, with the range.
    #[arg(long, default_value_t = 1)]
    repeats: usize,
    /// With --case: write the case's scenario (JSON) to this file instead of running it, so
    /// that a deployment runs exactly the graph the case measures (launch/bench.sh --hosts).
    #[arg(long, requires = "case")]
    write_scenario: Option<PathBuf>,
}

/// A case name: `<graph>-<variant>-<N>`, e.g. `ring-local-10000`.
fn case_spec(a: &ScaleArgs, name: &str) -> Result<ScenarioSpec, String> {
    let parts: Vec<&str> = name.split('-').collect();
    let [graph, variant, n] = parts[..] else {
        return Err(format!("bad case name `{name}`"));
    };
    let n: usize = n.parse().map_err(|e| format!("case `{name}`: {e}"))?;
    let mut spec = ScenarioSpec::from_file(&a.scenario).map_err(|e| e.to_string())?;
    spec.graph = match graph {
        "ring" => GraphSpec::Ring { n },
        // Mean degree about 4: N pi r^2 = 4, plus a little for the square's boundary.
        "rgg" => GraphSpec::RandomGeometric {
            n,
            radius: (4.4 / (std::f64::consts::PI * n as f64)).sqrt(),
            seed: 1,
            bridge: true,
        },
        other => return Err(format!("case `{name}`: unknown graph `{other}`")),
    };
    spec.estimates = match variant {
        "global" => EstimatesSpec::PushSum,
        "local" => EstimatesSpec::LocalPushSum { radius: None },
        other => return Err(format!("case `{name}`: unknown variant `{other}`")),
    };
    spec.name = name.into();
    spec.description = format!(
        "dscp scale case {name}: the environment and parameters of {}, with this graph and push-sum",
        a.scenario.display()
    );
    Ok(spec)
}

pub fn scale(a: &ScaleArgs) -> Result<(), String> {
    if let (Some(case), Some(path)) = (&a.case, &a.write_scenario) {
        let spec = case_spec(a, case)?;
        let json = serde_json::to_string_pretty(&spec).map_err(|e| e.to_string())?;
        return std::fs::write(path, json + "\n")
            .map_err(|e| format!("cannot write {}: {e}", path.display()));
    }
    if let Some(case) = &a.case {
        return run_case(a, case);
    }
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let spec = ScenarioSpec::from_file(&a.scenario).map_err(|e| e.to_string())?;
    println!(
        "dscp scale: in-process runner, kappa_p = {}, kappa_r = {}, environment of {} (one child process per case; {} cores)",
        spec.kappa_p,
        spec.kappa_r,
        a.scenario.display(),
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    println!(
        "{:<22} {:>6} {:>8} {:>8} {:>6} {:>10} {:>13} {:>13} {:>10} {:>12} {:>11} {:>10} {:>10}",
        "case",
        "N",
        "degree",
        "setup s",
        "iters",
        "iter/s",
        "us/agent-it",
        "us range",
        "RSS MiB",
        "state B/agt",
        "B/mix msg",
        "msgs/ag-it",
        "allocs/a-i"
    );
    for graph in ["ring", "rgg"] {
        for &n in &a.n {
            for variant in ["global", "local"] {
                let name = format!("{graph}-{variant}-{n}");
                if variant == "global" && n > a.max_global_n {
                    let d = 39.0;
                    println!(
                        "{name:<22} {n:>6}   skipped: the global push-sum holds 3 N^2 d floats = {:.0} GB",
                        3.0 * (n * n) as f64 * d * 8.0 / 1e9
                    );
                    continue;
                }
                let seconds = a.seconds.to_string();
                let scenario = a.scenario.display().to_string();
                let args = [
                    "scale",
                    "--case",
                    &name,
                    "--seconds",
                    &seconds,
                    "--scenario",
                    &scenario,
                ];
                let us = |v: &serde_json::Value| {
                    v["us_per_agent_iteration"].as_f64().unwrap_or(f64::NAN)
                };
                let mut runs = Vec::new();
                for _ in 0..a.repeats.max(1) {
                    runs.push(crate::bench::child_case(&exe, &name, &args)?);
                }
                runs.sort_by(|x, y| us(x).total_cmp(&us(y)));
                let range = format!("{:.1}-{:.1}", us(&runs[0]), us(&runs[runs.len() - 1]));
                let v = &runs[runs.len() / 2];
                let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
                println!(
                    "{name:<22} {n:>6} {:>8.2} {:>8.2} {:>6} {:>10.2} {:>13.1} {range:>13} {:>10.1} {:>12.0} {:>11.0} {:>10.1} {:>10.1}",
                    f("mean_degree"),
                    f("setup_s"),
                    v["iterations"],
                    f("iterations_per_s"),
                    f("us_per_agent_iteration"),
                    f("peak_rss_mib"),
                    f("state_bytes_per_agent"),
                    f("bytes_per_mix_message"),
                    f("messages_per_agent_iteration"),
                    f("allocations_per_agent_iteration"),
                );
            }
        }
    }
    Ok(())
}

fn run_case(a: &ScaleArgs, name: &str) -> Result<(), String> {
    let spec = case_spec(a, name)?;
    let t0 = Instant::now();
    let setup = Arc::new(spec.build().map_err(|e| e.to_string())?);
    let mut sim = InProcess::new(setup.clone());
    let setup_s = t0.elapsed().as_secs_f64();
    let setup_rss = common::run::metrics::peak_rss_mib();
    let n = setup.n();
    let t0 = Instant::now();
    let (allocs0, bytes0) = crate::alloc_count::totals();
    let messages0 = sim.stats().messages;
    let mut iterations = 0u64;
    while iterations < 2 || t0.elapsed().as_secs_f64() < a.seconds {
        sim.run_iteration()?;
        iterations += 1;
    }
    let wall = t0.elapsed().as_secs_f64();
    let (allocs1, bytes1) = crate::alloc_count::totals();
    let agent_iterations = (iterations * n as u64) as f64;
    let messages = (sim.stats().messages - messages0) as f64;
    let state: usize = sim
        .agents()
        .iter()
        .map(|x| x.push_sum().state_bytes())
        .sum();
    // Mix messages of up to 200 directed edges, spread over the agents.
    let (mut bytes, mut count) = (0usize, 0usize);
    let step = (n / 200).max(1);
    for agent in sim.agents().iter().step_by(step) {
        let i = agent.id();
        let k = 0;
        let to = setup.graph.neighbours(i)[k];
        let msg = NeighbourMsg {
            iteration: 1,
            from: i,
            to,
            body: agent.push_sum().outgoing(k),
        };
        bytes += serde_json::to_string(&msg)
            .map_err(|e| e.to_string())?
            .len();
        count += 1;
    }
    let v = serde_json::json!({
        "case": name,
        "n": n,
        "mean_degree": 2.0 * setup.graph.edges().len() as f64 / n as f64,
        "setup_s": setup_s,
        "iterations": iterations,
        "iterations_per_s": iterations as f64 / wall,
        "us_per_agent_iteration": wall / agent_iterations * 1e6,
        "messages_per_agent_iteration": messages / agent_iterations,
        "allocations_per_agent_iteration": (allocs1 - allocs0) as f64 / agent_iterations,
        "allocated_bytes_per_agent_iteration": (bytes1 - bytes0) as f64 / agent_iterations,
        "peak_rss_mib": common::run::metrics::peak_rss_mib(),
        "setup_rss_mib": setup_rss,
        "state_bytes_per_agent": state as f64 / n as f64,
        "bytes_per_mix_message": bytes as f64 / count as f64,
    });
    println!("{v}");
    Ok(())
}
