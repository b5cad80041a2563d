//! `dscp-watch`: records the traffic of a run as JSON lines (key, kind, payload), for
//! locality audits and for looking at a live run. Joins as a client of the run's router.
//! With `--expect-watchers 1` on the env-server, the run starts only once it is listening.

use clap::Parser;
use net::session::Inbox;
use net::{Keys, NetArgs};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};
use zenoh::sample::SampleKind;

#[derive(Parser)]
#[command(
    name = "dscp-watch",
    about = "Record every message of a DSCP run as JSON lines"
)]
struct Args {
    #[command(flatten)]
    net: NetArgs,
    /// Key expression to record (default <prefix>/<run>/**).
    #[arg(long)]
    key: Option<String>,
    /// Output file (default: standard output).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Stop after this many seconds.
    #[arg(long, default_value_t = 600.0)]
    timeout: f64,
}

#[tokio::main(flavor = "multi_thread", worker_threads = 1)]
async fn main() -> ExitCode {
    match run(Args::parse()).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dscp-watch: {e}");
            ExitCode::FAILURE
        }
    }
}

async fn run(args: Args) -> Result<(), String> {
    let keys = Keys::new(&args.net.prefix, &args.net.run)?;
    let key = args.key.clone().unwrap_or_else(|| keys.all());
    let config = args
        .net
        .zenoh_config(net::args::Mode::Client, &[], &["tcp/127.0.0.1:7447"])?;
    let session = net::session::open(config, Duration::from_secs(30)).await?;
    let mut inbox = Inbox::default();
    inbox.subscribe(&session, &key, 0).await?;
    let _token = session
        .liveliness()
        .declare_token(format!(
            "{}/alive/watch/{}",
            keys.base(),
            net::process_nonce()
        ))
        .await
        .map_err(|e| format!("cannot declare the liveliness token: {e}"))?;
    let mut out: Box<dyn Write> = match &args.out {
        Some(p) => Box::new(std::io::BufWriter::new(
            std::fs::File::create(p).map_err(|e| format!("{}: {e}", p.display()))?,
        )),
        None => Box::new(std::io::stdout()),
    };
    eprintln!("dscp-watch: recording {key}");
    let deadline = Instant::now() + Duration::from_secs_f64(args.timeout);
    let (stop, abort) = (keys.ctl("stop"), keys.ctl("abort"));
    while let Some(m) = inbox.next_before(deadline).await {
        let payload: serde_json::Value = serde_json::from_slice(&m.payload).unwrap_or_else(|_| {
            serde_json::Value::String(String::from_utf8_lossy(&m.payload).into_owned())
        });
        let kind = if m.kind == SampleKind::Put {
            "put"
        } else {
            "delete"
        };
        let line = serde_json::json!({ "key": m.key, "kind": kind, "payload": payload });
        writeln!(out, "{line}").map_err(|e| e.to_string())?;
        if m.key == stop || m.key == abort {
            break;
        }
    }
    out.flush().map_err(|e| e.to_string())?;
    let _ = session.close().await;
    Ok(())
}
