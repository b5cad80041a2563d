//! Fuzzing at scale (issue 34): mutated inputs of every key kind through the decoders, the
//! shells' checks and the cores (`cores`), and through the input paths of running processes
//! over Zenoh (`wire`). `dscp fuzz` (`cli`) drives both and prints inputs per second and every
//! outcome counted with its reason; `launch/fuzz.sh` runs the campaign.

mod cli;
pub mod cores;
pub mod mutate;
pub mod wire;

pub use cli::{fuzz, FuzzArgs};

use std::collections::BTreeMap;
use std::time::Duration;

/// What a fuzzing run delivered and what became of it.
#[derive(Default)]
pub struct Tally {
    /// Mutated inputs delivered.
    pub inputs: u64,
    /// Real messages of the runs the mutants were mixed into.
    pub real: u64,
    /// Runs started again (ended, or stalled by accepted mutants).
    pub runs: u64,
    /// Mutants per seed kind.
    pub by_kind: BTreeMap<&'static str, u64>,
    /// "<kind>: <outcome>: <reason class>" -> count.
    pub outcomes: BTreeMap<String, u64>,
    pub panics: u64,
    /// A core's driver error or an env core's refusal of a routed input (a bug: the shells
    /// never pass such inputs on).
    pub core_errors: u64,
    /// The first failures, each with its payload.
    pub failures: Vec<String>,
    /// The slowest single input and what it was.
    pub slowest: (Duration, String),
    pub elapsed: Duration,
}

impl Tally {
    pub fn rate(&self) -> f64 {
        self.inputs as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }

    /// The summary lines: the totals, then each outcome with its count.
    pub fn report(&self) -> String {
        let mut s = format!(
            "{} mutated inputs in {:.1} s ({:.0} inputs/s), mixed into {} real messages of {} runs; panics {}, core errors {}; slowest input {:.2} ms ({})\n",
            self.inputs,
            self.elapsed.as_secs_f64(),
            self.rate(),
            self.real,
            self.runs + 1,
            self.panics,
            self.core_errors,
            self.slowest.0.as_secs_f64() * 1e3,
            self.slowest.1
        );
        // Per kind: how many, and what became of them (the reasons: `reasons`).
        for (k, c) in &self.by_kind {
            let mut groups: BTreeMap<&str, u64> = BTreeMap::new();
            for (o, n) in &self.outcomes {
                if let Some(rest) = o.strip_prefix(k).and_then(|r| r.strip_prefix(": ")) {
                    *groups
                        .entry(rest.split(": ").next().unwrap_or(rest))
                        .or_default() += n;
                }
            }
            let parts: Vec<String> = groups.iter().map(|(g, n)| format!("{g} {n}")).collect();
            s += &format!("{k} ({c}): {}\n", parts.join("; "));
        }
        for f in self.failures.iter().take(5) {
            s += &format!("FAILURE: {f}\n");
        }
        s
    }

    /// Every outcome with its reason class and count.
    pub fn reasons(&self) -> String {
        self.outcomes
            .iter()
            .map(|(o, c)| format!("{c:>9}  {o}\n"))
            .collect()
    }
}
