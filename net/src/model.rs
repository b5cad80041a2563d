//! The env-server's client of a served transition model (`common::protocol::served`): each question is
//! a Zenoh query on `<prefix>/<run>/model/<kind>`, asked once a model serves the key, and
//! failed with an error naming the key and the question once `--model-timeout` is spent.
//!
//! A model may hold state the queries do not carry (a simulator, a PettingZoo environment, the
//! hello's graph): when the model has gone away since it last answered (a matching listener
//! counts the times no queryable serves the key; a question that ended without an answer, or
//! that the model answered `NOT_GREETED`, counts as a departure too: the listener may hear of
//! it late or not at all), the model that serves now is greeted again
//! and asked the questions of the episode in flight from its reset (one must appear within
//! `--model-timeout`), and each answer must equal the one recorded (a model is a
//! deterministic function of its queries); then the question goes on. So a model restarted
//! mid-episode leaves the run bit-identical.

use common::protocol::scenario::{EnvSpec, Setup};
use common::protocol::served::{ModelHello, ModelInfo, ModelQuery, ModelReply, NOT_GREETED};
use serde::de::DeserializeOwned;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Session;

pub struct ModelClient {
    /// First, so it is dropped before the querier it listens on (the other order logs "Unable
    /// to find MatchingListener": the querier's undeclaration took it already).
    _listener: zenoh::matching::MatchingListener<()>,
    /// One querier per kind (info, reset, step): it knows whether any model serves the key.
    queriers: Vec<(&'static str, zenoh::query::Querier<'static>)>,
    timeout: Duration,
    /// Questions answered, and the time spent waiting for them (for the cost per step).
    pub answered: u64,
    pub waited: Duration,
    /// The questions of the episode in flight since its reset, with their answers: what a
    /// restarted model is asked again.
    episode: Vec<(ModelQuery, ModelReply)>,
    /// The hello and the model's answer: a restarted model is greeted again first.
    hello: Option<(Vec<u8>, ModelInfo)>,
    /// Times the model went away (no queryable matched), and the count when it last answered
    /// a question of this episode.
    gone: Arc<AtomicU64>,
    gone_seen: u64,
    /// Times the episode was replayed to a restarted model (at most `MAX_REPLAYS` per
    /// question).
    pub replays: u64,
}

/// The first question of run `run` (`model/info`): the problem as the model may want it.
pub fn hello_of(setup: &Setup, run: &str) -> ModelHello {
    ModelHello {
        run: run.to_string(),
        scenario: setup.spec.name.clone(),
        n_agents: setup.n(),
        edges: setup.graph.edges(),
        kappa_r: setup.spec.kappa_r,
        params: match &setup.spec.environment {
            EnvSpec::Served(m) => m.params.clone(),
            _ => serde_json::Value::Null,
        },
    }
}

/// How a question failed.
enum Failure {
    /// The model answered with an error, or an answer that is not valid: final.
    Refused(String),
    /// No answer: no model serves the key, or it took too long.
    Lost(String),
    /// The query ended without an answer: the model that took it went away (SIGKILLed while
    /// it answered, say) or dropped it. Asked again, from the reset, once a model serves.
    Ended(String),
}

impl Failure {
    fn text(self) -> String {
        match self {
            Failure::Refused(e) | Failure::Lost(e) | Failure::Ended(e) => e,
        }
    }
}

/// Restarts of the model that one question may see.
const MAX_REPLAYS: usize = 3;

/// Counts one more departure of the model during question `q`; an error past `MAX_REPLAYS`.
fn another_restart(restarts: &mut usize, q: &ModelQuery) -> Result<(), String> {
    *restarts += 1;
    if *restarts > MAX_REPLAYS {
        return Err(format!(
            "the model went away {MAX_REPLAYS} times during {}",
            q.describe()
        ));
    }
    Ok(())
}

impl ModelClient {
    pub async fn new(
        session: &Session,
        keys: &crate::Keys,
        timeout: Duration,
    ) -> Result<ModelClient, String> {
        let mut queriers = Vec::new();
        for kind in ["info", "reset", "step"] {
            let key = keys.model(kind);
            let q = session
                .declare_querier(key.clone())
                .timeout(timeout)
                .await
                .map_err(|e| format!("cannot declare a querier on {key}: {e}"))?;
            queriers.push((kind, q));
        }
        let gone = Arc::new(AtomicU64::new(0));
        let count = gone.clone();
        // A test fault (docs/TESTING.md): the listener hears no departure, so that a restart
        // is found by the question that ends unanswered or the model's `NOT_GREETED` alone.
        let deaf = std::env::var_os("DSCP_FAULT_DEAF_MODEL_LISTENER").is_some();
        let step = &queriers.last().expect("the step querier").1;
        let listener = step
            .matching_listener()
            .callback(move |m: zenoh::matching::MatchingStatus| {
                if !m.matching() && !deaf {
                    count.fetch_add(1, Ordering::SeqCst);
                }
            })
            .await
            .map_err(|e| format!("cannot watch who serves {}: {e}", keys.model("step")))?;
        Ok(ModelClient {
            queriers,
            timeout,
            answered: 0,
            waited: Duration::ZERO,
            episode: Vec::new(),
            hello: None,
            gone,
            gone_seen: 0,
            _listener: listener,
            replays: 0,
        })
    }

    /// The first question: the model's sizes (checked by the caller). Waits up to `within`
    /// for a model to appear.
    pub async fn hello(
        &mut self,
        hello: &ModelHello,
        within: Duration,
    ) -> Result<ModelInfo, String> {
        let payload = serde_json::to_vec(hello).expect("serializable");
        let info: ModelInfo = self
            .query("info", payload.clone(), within, "the hello (model/info)")
            .await
            .map_err(Failure::text)?;
        self.hello = Some((payload, info.clone()));
        Ok(info)
    }

    /// One question of the episode, answered within `--model-timeout`; a restarted model is
    /// first brought to where the episode is (module doc).
    pub async fn ask(&mut self, q: &ModelQuery) -> Result<ModelReply, String> {
        let started = Instant::now();
        if q.is_reset() {
            self.episode.clear();
        }
        let mut restarts = 0;
        // The last question ended unanswered and the matching listener did not hear of a
        // departure (it may hear of it later than the query ends): the model that serves now
        // is treated as a new one all the same.
        let mut ended = false;
        let reply = loop {
            let seen = self.gone.load(Ordering::SeqCst);
            if seen != self.gone_seen || ended {
                // The model left since it last answered: the one serving now (it may hold
                // another state, or none: not even the hello) is greeted and asked the
                // episode again first (at a reset, only greeted: the episode is empty).
                another_restart(&mut restarts, q)?;
                eprintln!(
                    "env-server: the model went away during iteration {}; greeting the one serving now and asking it the {} questions of the episode again from the reset",
                    q.iteration,
                    self.episode.len()
                );
                match self.replay().await {
                    Ok(()) => {
                        self.gone_seen = seen;
                        ended = false;
                    }
                    Err(Failure::Lost(_) | Failure::Ended(_)) => continue,
                    Err(Failure::Refused(e)) => return Err(e),
                }
                continue;
            }
            match self.once(q).await {
                // Answered by the model that answered the episode so far (or at its reset).
                Ok(r) if self.gone.load(Ordering::SeqCst) == seen => {
                    self.gone_seen = seen;
                    break r;
                }
                // Answered, but the model went away meanwhile: ask again.
                Ok(_) => another_restart(&mut restarts, q)?,
                Err(Failure::Refused(e)) => return Err(e),
                Err(Failure::Ended(e)) => {
                    // Usually the model went away: the listener hears of it a moment later
                    // (and one replay covers it). If it does not, the model dropped the
                    // question, or the listener is slow: asked again all the same.
                    let until = Instant::now() + Duration::from_millis(500);
                    while self.gone.load(Ordering::SeqCst) == seen && Instant::now() < until {
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                    ended = self.gone.load(Ordering::SeqCst) == seen;
                    tracing::debug!("{e}: asking again");
                }
                Err(Failure::Lost(e)) => {
                    // Gone, or only late? The listener hears of a departure a moment later.
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    if self.gone.load(Ordering::SeqCst) == seen || restarts >= MAX_REPLAYS {
                        return Err(e);
                    }
                    if q.is_reset() {
                        restarts += 1;
                    }
                }
            }
        };
        self.episode.push((q.clone(), reply.clone()));
        self.waited += started.elapsed();
        self.answered += 1;
        Ok(reply)
    }

    async fn once(&self, q: &ModelQuery) -> Result<ModelReply, Failure> {
        let payload = serde_json::to_vec(q).expect("serializable");
        self.query(q.kind(), payload, self.timeout, &q.describe())
            .await
    }

    /// Asks the questions of the episode again, from its reset, of the model that serves now;
    /// each answer must be the one recorded.
    async fn replay(&mut self) -> Result<(), Failure> {
        self.replays += 1;
        if let Some((payload, recorded)) = &self.hello {
            let what = "the hello (model/info) again";
            let info: ModelInfo = self
                .query("info", payload.clone(), self.timeout, what)
                .await?;
            if info != *recorded {
                return Err(Failure::Refused(format!(
                    "the restarted model answered the hello with {info:?}, the first one with {recorded:?}"
                )));
            }
        }
        for (k, (q, recorded)) in self.episode.iter().enumerate() {
            let r = self.once(q).await?;
            if r != *recorded {
                return Err(Failure::Refused(format!(
                    "the restarted model answered {} (question {k} of the replay) otherwise than before: {} against {}: it is not a deterministic function of its queries",
                    q.describe(),
                    serde_json::to_string(&r).unwrap_or_default(),
                    serde_json::to_string(recorded).unwrap_or_default()
                )));
            }
        }
        Ok(())
    }

    /// Asks once a model serves the key (waiting up to `within` for one to appear); the
    /// answer must come within `--model-timeout`.
    async fn query<T: DeserializeOwned>(
        &self,
        kind: &str,
        payload: Vec<u8>,
        within: Duration,
        what: &str,
    ) -> Result<T, Failure> {
        let querier = &self
            .queriers
            .iter()
            .find(|(k, _)| *k == kind)
            .expect("a kind")
            .1;
        let key = querier.key_expr().to_string();
        let deadline = Instant::now() + within;
        loop {
            let serving = querier
                .matching_status()
                .await
                .map_err(|e| Failure::Lost(format!("cannot query {key}: {e}")))?
                .matching();
            if serving {
                break;
            }
            if Instant::now() >= deadline {
                return Err(Failure::Lost(format!("no model serves {key}: nobody answered {what} within {within:?} (start the model server, e.g. tools/serve_model.py, with the --run and --prefix of this run)")));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let replies = querier
            .get()
            .payload(payload)
            .await
            .map_err(|e| Failure::Lost(format!("cannot query {key}: {e}")))?;
        let late = format!(
            "the model serving {key} did not answer {what} within {:?} (--model-timeout)",
            self.timeout
        );
        // The first reply decides; a query that ends without one: the model took it and
        // left, or dropped it.
        let Ok(reply) = replies.recv_async().await else {
            return Err(Failure::Ended(format!(
                "the query {what} on {key} ended without an answer (the model went away or dropped it)"
            )));
        };
        match reply.result() {
            Ok(sample) => {
                let bytes = sample.payload().to_bytes();
                let r = serde_json::from_slice(&bytes).map_err(|e| {
                    Failure::Refused(format!(
                        "the model's reply to {what} on {key} is not valid: {e}"
                    ))
                })?;
                Ok(r)
            }
            Err(e) => {
                let text = e.payload().try_to_string().map(|s| s.into_owned());
                let text = text.unwrap_or_else(|_| "(not text)".into());
                // zenoh's own reply when the time is up.
                if text.contains("Timeout") {
                    return Err(Failure::Lost(late));
                }
                // A model that restarted since the hello (the matching listener may not hear
                // of every departure: nemesis seed 92 trial 0 under partitions).
                if text.contains(NOT_GREETED) {
                    return Err(Failure::Ended(format!(
                        "the model serving {key} answered {what}: {text}"
                    )));
                }
                Err(Failure::Refused(format!(
                    "the model on {key} answered {what} with an error: {text}"
                )))
            }
        }
    }
}
