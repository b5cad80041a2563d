//! `dscp-acl`: writes the Zenoh configuration of an authenticated deployment, generated from
//! the scenario's graph (see `net::acl`): `env-server.json5` (the router: user/password
//! dictionary and ACL rules, deny by default), `agent-<i>.json5` and `watch.json5` (clients
//! with their own credentials), and `passwords.txt` (the router's dictionary; mode 0600).
//!
//!   dscp-acl --scenario scenarios/paper-path-planning.json --run paper --out results/acl \
//!            --listen tcp/0.0.0.0:7447 --connect tcp/10.0.0.1:7447
//!   env-server --run paper --config results/acl/env-server.json5
//!   agent --id 3 --run paper --config results/acl/agent-3.json5
//!
//! The files are secrets: it refuses to write them inside a git work tree where git would
//! track them (a folder that `.gitignore` does not cover), so that nobody commits them.
//!
//! With `--tls` (and `tls/` endpoints) it also writes `tls/`: a certificate authority made for
//! this deployment (`ca.pem`, its key `ca-key.pem`) and a certificate and key per process, and
//! sets every config to mutual TLS (`net::tls`); user/password and the ACL stay on top.

use clap::Parser;
use std::io::Read;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "dscp-acl",
    about = "Generate the Zenoh configs of an authenticated DSCP deployment"
)]
struct Args {
    #[arg(long, default_value = "scenarios/paper-path-planning.json")]
    scenario: PathBuf,
    #[command(flatten)]
    overrides: common::run::cli::Overrides,
    #[arg(long, default_value = "paper")]
    run: String,
    #[arg(long, default_value = "dscp")]
    prefix: String,
    /// Where the router (env-server) listens.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    listen: String,
    /// Where the clients connect.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: String,
    /// The folder to write (created; existing files are replaced). Refused inside a git work
    /// tree unless git ignores it (`results/` is ignored in this repository).
    #[arg(long, default_value = "results/acl")]
    out: PathBuf,
    /// Also TLS with mutual authentication: a certificate authority and a certificate per
    /// process in <out>/tls/ (use tls/HOST:PORT endpoints).
    #[arg(long)]
    tls: bool,
    /// Also this many spare identities, ids N.. beyond the run's (its universe under a
    /// schedule): credentials, ACL rules and certificates for agents that join the running
    /// deployment later (`agent --id K --join --neighbours ...`).
    #[arg(long, default_value_t = 0)]
    spares: usize,
    /// Grant every agent the edge keys to every other agent, not only to its neighbours in
    /// the schedule's epochs: for live edge changes (`agent --move-at`), whose new edges the
    /// rules cannot know in advance (without it the router drops a moved agent's messages to
    /// its new neighbours and the run fails after --patience). Receivers still refuse a
    /// message from an agent that is no neighbour in the epoch.
    #[arg(long)]
    movable: bool,
    /// Also one identity per agent host, `host-<h>.json5` (and its certificate), for the
    /// placement of `dscp hosts SCENARIO --hosts H` (`agent --ids`): its ACL rules are the
    /// union of its agents' and its batch keys.
    #[arg(long, default_value_t = 0)]
    hosts: usize,
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dscp-acl: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Refuses a folder inside a git work tree that git would track: the passwords and keys
/// would be one `git add .` away from being published. Outside git, or where git is not
/// installed, nothing to check.
fn refuse_tracked(out: &std::path::Path) -> Result<(), String> {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .arg("-C")
            .arg(out)
            .args(args)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
    };
    match git(&["rev-parse", "--is-inside-work-tree"]) {
        Ok(s) if s.success() => {}
        _ => return Ok(()),
    }
    // check-ignore exits 0 when the path is ignored; a probe file stands for what we write.
    match git(&["check-ignore", "-q", "--no-index", "passwords.txt"]) {
        Ok(s) if s.success() => Ok(()),
        _ => Err(format!(
            "{} is inside a git work tree and not ignored: the passwords and keys written \
             there would be committed with the next `git add`. Write them outside the \
             repository, or into an ignored folder (the default, results/acl, is ignored \
             here), or add the folder to .gitignore first",
            out.display()
        )),
    }
}

/// 128 bits from the OS, as hex.
fn secret() -> Result<String, String> {
    let mut b = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut b))
        .map_err(|e| format!("cannot read /dev/urandom for passwords: {e}"))?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

fn run(args: &Args) -> Result<(), String> {
    let spec = common::run::cli::load_spec(&args.scenario, &args.overrides)?;
    let setup = spec
        .build()
        .map_err(|e| format!("scenario {}: {e}", args.scenario.display()))?;
    let keys = net::Keys::new(&args.prefix, &args.run)?;
    std::fs::create_dir_all(&args.out)
        .map_err(|e| format!("cannot create {}: {e}", args.out.display()))?;
    let out = args.out.canonicalize().map_err(|e| e.to_string())?;
    refuse_tracked(&out)?;
    let dict_path = out.join("passwords.txt");
    let mut err = None;
    // The graph of every epoch of the schedule (the edges an agent may ever use).
    let m = spec
        .membership()
        .map_err(|e| format!("scenario {}: {e}", args.scenario.display()))?;
    let u = setup.n();
    let graphs = m
        .epochs()
        .iter()
        .map(|e| {
            e.graph(u)
                .map_err(|e| format!("scenario {}: {e}", args.scenario.display()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let peers = match args.movable {
        false => net::acl::peers(&graphs, args.spares),
        true => net::acl::all_pairs(graphs.iter().map(|g| g.n()).max().unwrap_or(u) + args.spares),
    };
    let hosts: Vec<(String, Vec<usize>)> = match args.hosts {
        0 => Vec::new(),
        h => common::model::placement::bfs_parts(&setup.graph, h)
            .map_err(|e| format!("--hosts {h}: {e}"))?
            .into_iter()
            .map(|p| (format!("h{}", p[0]), p))
            .collect(),
    };
    let d = net::acl::generate(
        &keys,
        &peers,
        &hosts,
        &args.listen,
        &args.connect,
        &dict_path.display().to_string(),
        |_| {
            secret().unwrap_or_else(|e| {
                err = Some(e);
                String::new()
            })
        },
    );
    if let Some(e) = err {
        return Err(e);
    }
    let write = |path: PathBuf, text: String| -> Result<(), String> {
        use std::os::unix::fs::OpenOptionsExt;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&path)
            .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        std::io::Write::write_all(&mut f, text.as_bytes())
            .map_err(|e| format!("cannot write {}: {e}", path.display()))
    };
    write(dict_path, d.dictionary)?;
    let mut configs = d.configs;
    if args.tls {
        for (flag, e) in [("--listen", &args.listen), ("--connect", &args.connect)] {
            if !e.starts_with("tls/") {
                return Err(format!("--tls needs tls/ endpoints, {flag} is {e}"));
            }
        }
        let dir = out.join("tls");
        std::fs::create_dir_all(&dir)
            .map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
        let ca = net::tls::Authority::new(&net::tls::authority_name(&args.run))?;
        write(dir.join("ca.pem"), ca.pem())?;
        // To issue certificates for more processes later (net::tls::Authority::from_key_pem);
        // like passwords.txt, it stays with the operator, not on the process machines.
        write(dir.join("ca-key.pem"), ca.key_pem())?;
        let hosts = net::tls::hosts_of(&[&args.listen, &args.connect]);
        for (name, cfg) in configs.iter_mut() {
            let (cert, key) = ca.issue(name, &hosts, net::tls::Validity::default())?;
            let files = net::tls::ProcessFiles::of(&dir, name);
            write(files.cert.clone(), cert)?;
            write(files.key.clone(), key)?;
            net::tls::configure(cfg, &files, name == "env-server");
        }
    }
    for (name, cfg) in &configs {
        write(
            out.join(format!("{name}.json5")),
            serde_json::to_string_pretty(cfg).expect("json") + "\n",
        )?;
    }
    println!(
        "dscp-acl: wrote {} configs and passwords.txt{} to {} (run `{}`, {} agents{}; deny by default)",
        configs.len(),
        if args.tls {
            ", a certificate authority and a certificate per process (tls/)"
        } else {
            ""
        },
        out.display(),
        args.run,
        setup.n(),
        match args.spares {
            0 => String::new(),
            k => format!(" and {k} spare identities, ids {u}..={}", u + k - 1),
        }
    );
    Ok(())
}
