//! `dscp run` of a served scenario (`"kind": "served"`): its model, another process in any
//! language, answers over Zenoh exactly as in a deployment (net::model::ModelClient, the
//! env-server's client, with its timeouts and its replay to a restarted model), here to a
//! Zenoh session of this process listening on `--model-listen`. `--model CMD` starts the
//! model with DSCP_CONNECT, DSCP_RUN and DSCP_PREFIX set, as launch/local.sh does, logs it
//! to <run folder>/model.log and stops it at the end; a scenario of tools/sumo_model.py
//! (`environment.params.sumo`) brings its own command. So a traffic experiment runs in one
//! command, and the deployed run of the same scenario is bit-identical to it.

use common::protocol::scenario::Setup;
use common::protocol::served::check_info;
use common::run::sim::Model;
use serde::Serialize;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How `dscp run` reaches a served model.
#[derive(Clone, Debug, Serialize)]
pub struct ModelOptions {
    /// The endpoint this process listens on for the model (a Zenoh router).
    pub listen: String,
    /// The model's command line (run by `sh -c`), or none: a model started by the user.
    pub command: Option<String>,
    /// Seconds a question may take (the env-server's `--model-timeout`).
    pub timeout: f64,
    /// Seconds to wait for the model's first answer (it may build its state first).
    pub hello_within: f64,
}

/// The command of a model that the scenario names itself: tools/sumo_model.py's scenarios.
pub fn default_command(setup: &Setup, scenario: &Path) -> Option<String> {
    let served = match &setup.spec.environment {
        common::protocol::scenario::EnvSpec::Served(m) => m,
        _ => return None,
    };
    served.params.get("sumo").map(|_| {
        format!(
            "exec python3 tools/sumo_model.py serve '{}'",
            scenario.display()
        )
    })
}

/// The policy evaluation of a scenario that names its own (policy_eval.rs): for
/// tools/sumo_model.py's, the whole demand driven by the policy on SUMO seeds 901 and 902,
/// which training (the pool's seed) and `sumo_model.py report` (101-103) do not use, sampled
/// and by its most likely phase (the deployed controller: `most_likely_delay`).
pub fn default_policy_eval(setup: &Setup, scenario: &Path) -> Option<String> {
    default_command(setup, scenario)?;
    Some(format!(
        "exec python3 tools/sumo_model.py control '{}' --controller dscp --theta \"$DSCP_THETA\" --also-most-likely --seeds 901,902 --json \"$DSCP_EVAL_OUT\"",
        scenario.display()
    ))
}

/// A connected, checked model: `model()` answers the in-process runner's questions.
pub struct RemoteModel {
    // Dropped in this order: the client's listener before its session, both in the runtime.
    client: Arc<Mutex<net::model::ModelClient>>,
    _session: zenoh::Session,
    runtime: Arc<tokio::runtime::Runtime>,
    child: Option<Child>,
}

impl RemoteModel {
    /// Listens, starts the model (with a command), greets it with the run's hello and checks
    /// its sizes against the scenario. `dir`: the run folder (model.log).
    pub fn start(setup: &Setup, opts: &ModelOptions, dir: &Path) -> Result<RemoteModel, String> {
        let served = setup.env.served().ok_or("the scenario is not served")?;
        let run = setup.spec.name.clone();
        let keys = net::Keys::new("dscp", &run)?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(|e| format!("cannot start the runtime of the model's session: {e}"))?;
        let args = net::args::NetArgs {
            connect: Vec::new(),
            listen: vec![opts.listen.clone()],
            config: None,
            mode: None,
            run: run.clone(),
            prefix: "dscp".into(),
        };
        let config = args.zenoh_config(net::args::Mode::Router, &[], &[])?;
        let timeout = Duration::from_secs_f64(opts.timeout);
        let (session, client) = runtime.block_on(async {
            let session = net::session::open(config, Duration::from_secs(10))
                .await
                .map_err(|e| listen_hint(e, &opts.listen))?;
            let client = net::model::ModelClient::new(&session, &keys, timeout).await?;
            Ok::<_, String>((session, client))
        })?;
        let child = match &opts.command {
            None => None,
            Some(cmd) => {
                let log_path = dir.join("model.log");
                let log = std::fs::File::create(&log_path)
                    .map_err(|e| format!("cannot write {}: {e}", log_path.display()))?;
                let err = log.try_clone().map_err(|e| e.to_string())?;
                let mut command = Command::new("sh");
                // SAFETY: prctl, getppid and raise are async-signal-safe; the closure
                // allocates nothing. A model must not outlive a run that was killed (SIGKILL
                // runs no Drop): it would answer the resumed run's questions beside the new
                // one. SIGKILL, not SIGTERM: tools/sumo_model.py catches SIGTERM to remove its
                // pool of saved states, and a Python handler runs only once the interpreter
                // has control again, so a model blocked in a wait could outlive its run; the
                // folder of a pool left behind is removed by the next model that starts. (Drop, the
                // orderly stop, still sends SIGTERM first.) A run killed between the fork
                // and the prctl is seen by the parent id.
                let parent = std::process::id() as libc::pid_t;
                unsafe {
                    command.pre_exec(move || {
                        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                        if libc::getppid() != parent {
                            libc::raise(libc::SIGKILL);
                        }
                        Ok(())
                    });
                }
                let child = command
                    .arg("-c")
                    .arg(cmd)
                    .env("DSCP_CONNECT", &opts.listen)
                    .env("DSCP_RUN", &run)
                    .env("DSCP_PREFIX", "dscp")
                    .stdout(log)
                    .stderr(err)
                    .spawn()
                    .map_err(|e| format!("cannot start the model `{cmd}`: {e}"))?;
                tracing::info!(
                    "served model: {cmd} (pid {}, log {})",
                    child.id(),
                    log_path.display()
                );
                Some(child)
            }
        };
        let mut me = RemoteModel {
            client: Arc::new(Mutex::new(client)),
            _session: session,
            runtime: Arc::new(runtime),
            child,
        };
        let key = keys.model("info");
        tracing::info!("asking for the served model on {key} at {}", opts.listen);
        let hello = net::model::hello_of(setup, &run);
        let within = Duration::from_secs_f64(opts.hello_within);
        let info = {
            let mut client = me.client.lock().expect("not poisoned");
            me.runtime.block_on(client.hello(&hello, within))
        };
        let info = info.map_err(|e| me.failed(e))?;
        check_info(served, setup.n(), &info).map_err(|e| me.failed(format!("{key}: {e}")))?;
        Ok(me)
    }

    /// An error, with what the model printed when it has stopped already.
    fn failed(&mut self, e: String) -> String {
        match self.child.as_mut().map(|c| c.try_wait()) {
            Some(Ok(Some(status))) => format!("{e} (the model exited: {status}; see model.log)"),
            _ => e,
        }
    }

    /// The in-process runner's model: each question asked over Zenoh, within the timeout.
    pub fn model(&self) -> Model {
        let (runtime, client) = (self.runtime.clone(), self.client.clone());
        Arc::new(move |q| {
            let mut client = client.lock().expect("not poisoned");
            runtime.block_on(client.ask(q))
        })
    }
}

impl Drop for RemoteModel {
    /// The model is asked to stop (SIGTERM: it may clean up, e.g. its pool of saved states),
    /// and killed if it has not within 5 s.
    fn drop(&mut self) {
        let Some(c) = self.child.as_mut() else {
            return;
        };
        let _ = Command::new("kill").arg(c.id().to_string()).status();
        for _ in 0..50 {
            if !matches!(c.try_wait(), Ok(None)) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// The error of a session that could not listen, with what to do when the address is taken
/// (two `dscp run`s of served scenarios at once both default to port 7447).
fn listen_hint(e: String, listen: &str) -> String {
    if e.contains("Address already in use") {
        format!("{e}\n{listen} is taken (another run's model listener?): give this run its own --model-listen, e.g. tcp/127.0.0.1:7448")
    } else {
        e
    }
}
