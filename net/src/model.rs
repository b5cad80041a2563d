//! The env-server's client of a served transition model (`common::protocol::served`): each question is
//! a Zenoh query on `<prefix>/<run>/model/<kind>`, asked once a model serves the key, and
//! failed with an error naming the key and the question once `--model-timeout` is spent.

use common::protocol::served::{ModelHello, ModelInfo, ModelQuery, ModelReply};
use serde::de::DeserializeOwned;
use std::time::{Duration, Instant};
use zenoh::Session;

pub struct ModelClient {
    /// One querier per kind (info, reset, step): it knows whether any model serves the key.
    queriers: Vec<(&'static str, zenoh::query::Querier<'static>)>,
    timeout: Duration,
    /// Questions answered, and the time spent waiting for them (for the cost per step).
    pub answered: u64,
    pub waited: Duration,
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
        Ok(ModelClient {
            queriers,
            timeout,
            answered: 0,
            waited: Duration::ZERO,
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
        self.query("info", payload, within, "the hello (model/info)")
            .await
    }

    /// One question of the episode, answered within `--model-timeout`.
    pub async fn ask(&mut self, q: &ModelQuery) -> Result<ModelReply, String> {
        let payload = serde_json::to_vec(q).expect("serializable");
        let started = Instant::now();
        let r = self
            .query(q.kind(), payload, self.timeout, &q.describe())
            .await?;
        self.waited += started.elapsed();
        self.answered += 1;
        Ok(r)
    }

    /// Asks once a model serves the key (waiting up to `within` for one to appear); the
    /// answer must come within `--model-timeout`.
    async fn query<T: DeserializeOwned>(
        &self,
        kind: &str,
        payload: Vec<u8>,
        within: Duration,
        what: &str,
    ) -> Result<T, String> {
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
                .map_err(|e| format!("cannot query {key}: {e}"))?
                .matching();
            if serving {
                break;
            }
            if Instant::now() >= deadline {
                return Err(format!("no model serves {key}: nobody answered {what} within {within:?} (start the model server, e.g. tools/serve_model.py, with the --run and --prefix of this run)"));
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let replies = querier
            .get()
            .payload(payload)
            .await
            .map_err(|e| format!("cannot query {key}: {e}"))?;
        let late = format!(
            "the model serving {key} did not answer {what} within {:?} (--model-timeout)",
            self.timeout
        );
        // The first reply decides; a query that ends without one: the model took it and
        // never answered, or left.
        let Ok(reply) = replies.recv_async().await else {
            return Err(late);
        };
        match reply.result() {
            Ok(sample) => {
                let bytes = sample.payload().to_bytes();
                serde_json::from_slice(&bytes)
                    .map_err(|e| format!("the model's reply to {what} on {key} is not valid: {e}"))
            }
            Err(e) => {
                let text = e.payload().try_to_string().map(|s| s.into_owned());
                let text = text.unwrap_or_else(|_| "(not text)".into());
                // zenoh's own reply when the time is up.
                if text.contains("Timeout") {
                    return Err(late);
                }
                Err(format!(
                    "the model on {key} answered {what} with an error: {text}"
                ))
            }
        }
    }
}
