//! `dscp fuzz cores`: mutated inputs of every key kind through the decoders, the shells'
//! checks and the cores, counted by outcome and reason. `dscp fuzz wire`: mutants a receiver
//! must refuse, published into a running deployment (`launch/fuzz.sh` runs both).

use super::{cores, wire};
use clap::{Args, Subcommand};
use common::protocol::scenario::Setup;
use common::run::cli::{load_spec, Overrides};
use net::args::{Mode, NetArgs};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

#[derive(Args)]
pub struct FuzzArgs {
    #[command(subcommand)]
    what: What,
}

#[derive(Subcommand)]
enum What {
    /// Mutants through the decoders, the shells' checks and the cores, in this process.
    Cores {
        #[arg(long, default_value = "scenarios/paper-path-planning.json")]
        scenario: PathBuf,
        /// For a served scenario: the tables that answer its model's queries.
        #[arg(long)]
        reference: Option<PathBuf>,
        #[command(flatten)]
        overrides: Overrides,
        #[arg(long, default_value_t = 1_000_000)]
        inputs: u64,
        /// The seed of the mutations (the scenario's own `--seed` is an override).
        #[arg(long, default_value_t = 1)]
        fuzz_seed: u64,
        /// Mutants delivered between two real messages.
        #[arg(long, default_value_t = 2)]
        per_message: u32,
        /// Iterations of each run the mutants are mixed into.
        #[arg(long, default_value_t = 6)]
        run_length: u64,
        /// Agents grouped into this many hosts (for the batch keys).
        #[arg(long, default_value_t = 2)]
        hosts: usize,
        /// Also print every outcome with its reason class.
        #[arg(long)]
        reasons: bool,
    },
    /// Mutants the receivers must refuse, published into a running deployment.
    Wire {
        #[arg(long, default_value = "scenarios/paper-path-planning.json")]
        scenario: PathBuf,
        #[command(flatten)]
        overrides: Overrides,
        #[arg(long, default_value_t = 20_000)]
        messages: u64,
        /// Mutants per second, at most.
        #[arg(long, default_value_t = 2_000.0)]
        rate: f64,
        #[arg(long, default_value_t = 1)]
        fuzz_seed: u64,
        /// Stop once the run reaches this iteration (every mutant must arrive before the
        /// agents' final statuses).
        #[arg(long)]
        stop_at: u64,
        /// The run's agents are in agent hosts (resend requests are then left out).
        #[arg(long)]
        hosts: bool,
        /// Seconds without traffic of the run before giving up.
        #[arg(long, default_value_t = 30.0)]
        quiet: f64,
        #[command(flatten)]
        net: NetArgs,
    },
}

fn setup(path: &Path, overrides: &Overrides) -> Result<Setup, String> {
    // build_with: a served scenario too (its model is the reference's tables here).
    load_spec(path, overrides)?
        .build_with(common::protocol::scenario::no_custom_env)
        .map_err(|e| format!("scenario {}: {e}", path.display()))
}

/// Runs `dscp fuzz`; an error when a mutant made a core panic or fail.
pub fn fuzz(args: FuzzArgs) -> Result<(), String> {
    match args.what {
        What::Cores {
            scenario,
            reference,
            overrides,
            inputs,
            fuzz_seed: seed,
            per_message,
            run_length: iterations,
            hosts,
            reasons,
        } => {
            let o = cores::Options {
                setup: Arc::new(setup(&scenario, &overrides)?),
                reference: reference
                    .as_deref()
                    .map(|r| setup(r, &Overrides::default()))
                    .transpose()?
                    .map(Arc::new),
                inputs,
                seed,
                per_message,
                iterations,
                hosts,
            };
            println!(
                "dscp fuzz cores: {} (seed {seed}, {inputs} inputs, {per_message} per real message, runs of {iterations} iterations, {hosts} hosts)",
                scenario.display()
            );
            let t = cores::run(&o, &mut |t| {
                eprintln!(
                    "  {} inputs, {:.0}/s, panics {}, core errors {}",
                    t.inputs,
                    t.rate(),
                    t.panics,
                    t.core_errors
                )
            });
            print!("{}", t.report());
            if reasons {
                print!("{}", t.reasons());
            }
            if t.panics + t.core_errors > 0 {
                return Err(format!(
                    "{} panics and {} core errors (above)",
                    t.panics, t.core_errors
                ));
            }
            Ok(())
        }
        What::Wire {
            scenario,
            overrides,
            messages,
            rate,
            fuzz_seed: seed,
            stop_at,
            hosts,
            quiet,
            net,
        } => {
            let o = wire::WireOptions {
                setup: setup(&scenario, &overrides)?,
                keys: net::Keys::new(&net.prefix, &net.run)?,
                run: net.run.clone(),
                messages,
                rate,
                seed,
                stop_at,
                quiet: Duration::from_secs_f64(quiet),
                hosts,
            };
            let config = net.zenoh_config(Mode::Client, &[], &["tcp/127.0.0.1:7447"])?;
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            rt.block_on(async {
                let session = net::session::open(config, Duration::from_secs(30)).await?;
                let t = wire::run(&session, &o, &mut |t| {
                    eprintln!("  published {}, up to iteration {}", t.published, t.last_iteration)
                })
                .await;
                let _ = session.close().await;
                let t = t?;
                println!(
                    "dscp fuzz wire: published {} mutants ({} more would decode: not sent), up to iteration {}; expected rejections: {}",
                    t.published, t.decodable, t.last_iteration, t.expected
                );
                let kinds: Vec<String> = t.by_kind.iter().map(|(k, c)| format!("{k} {c}")).collect();
                println!("per kind: {}", kinds.join("; "));
                Ok(())
            })
        }
    }
}
