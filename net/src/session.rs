//! Opening a session (with bounded retries) and funnelling subscriptions into one inbox.

use std::time::{Duration, Instant};
use tokio::sync::mpsc::{unbounded_channel, UnboundedReceiver, UnboundedSender};
use zenoh::sample::SampleKind;
use zenoh::{Config, Session};

/// A received sample: key, payload, and whether it is a put or a delete (liveliness loss).
#[derive(Debug)]
pub struct Incoming {
    pub key: String,
    pub payload: Vec<u8>,
    pub kind: SampleKind,
    /// Which subscription it came through (the index given to `subscribe`).
    pub source: usize,
}

/// Opens a session, retrying until `timeout` (a client cannot open before its router is up).
pub async fn open(config: Config, timeout: Duration) -> Result<Session, String> {
    let deadline = Instant::now() + timeout;
    loop {
        match zenoh::open(config.clone()).await {
            Ok(s) => return Ok(s),
            Err(e) if Instant::now() < deadline => {
                tracing::debug!("zenoh session not open yet: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => {
                return Err(format!(
                    "cannot open a Zenoh session within {timeout:?}: {e}"
                ))
            }
        }
    }
}

/// Declares the liveliness token `key` (held until dropped).
pub async fn declare_token(
    session: &Session,
    key: &str,
) -> Result<zenoh::liveliness::LivelinessToken, String> {
    session
        .liveliness()
        .declare_token(key.to_string())
        .await
        .map_err(|e| format!("cannot declare the liveliness token: {e}"))
}

/// The keys of the liveliness tokens matching `key` now (a liveliness query; what has not
/// answered within `timeout` is left out).
pub async fn live_tokens(
    session: &Session,
    key: &str,
    timeout: std::time::Duration,
) -> Result<Vec<String>, String> {
    let replies = session
        .liveliness()
        .get(key.to_string())
        .timeout(timeout)
        .await
        .map_err(|e| format!("cannot query the liveliness tokens on {key}: {e}"))?;
    let mut keys = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            keys.push(sample.key_expr().as_str().to_string());
        }
    }
    Ok(keys)
}

/// Subscriptions that all deliver into one inbox. Keep it alive: dropping it undeclares them.
pub struct Inbox {
    tx: UnboundedSender<Incoming>,
    pub rx: UnboundedReceiver<Incoming>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    liveliness: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Default for Inbox {
    fn default() -> Self {
        let (tx, rx) = unbounded_channel();
        Inbox {
            tx,
            rx,
            subscribers: Vec::new(),
            liveliness: Vec::new(),
        }
    }
}

impl Inbox {
    pub async fn subscribe(
        &mut self,
        session: &Session,
        key: &str,
        source: usize,
    ) -> Result<(), String> {
        let tx = self.tx.clone();
        let sub = session
            .declare_subscriber(key.to_string())
            .callback(move |s| {
                let _ = tx.send(Incoming {
                    key: s.key_expr().as_str().to_string(),
                    payload: s.payload().to_bytes().into_owned(),
                    kind: s.kind(),
                    source,
                });
            })
            .await
            .map_err(|e| format!("cannot subscribe to {key}: {e}"))?;
        self.subscribers.push(sub);
        Ok(())
    }

    /// Liveliness tokens matching `key`, including those already present.
    pub async fn watch_liveliness(
        &mut self,
        session: &Session,
        key: &str,
        source: usize,
    ) -> Result<(), String> {
        let tx = self.tx.clone();
        let sub = session
            .liveliness()
            .declare_subscriber(key.to_string())
            .history(true)
            .callback(move |s| {
                let _ = tx.send(Incoming {
                    key: s.key_expr().as_str().to_string(),
                    payload: Vec::new(),
                    kind: s.kind(),
                    source,
                });
            })
            .await
            .map_err(|e| format!("cannot watch liveliness on {key}: {e}"))?;
        self.liveliness.push(sub);
        Ok(())
    }

    /// The next sample, or None when `deadline` passes first.
    pub async fn next_before(&mut self, deadline: Instant) -> Option<Incoming> {
        let left = deadline.saturating_duration_since(Instant::now());
        tokio::time::timeout(left, self.rx.recv())
            .await
            .ok()
            .flatten()
    }
}

/// The payloads this process published: messages and bytes, before Zenoh's framing (what
/// `launch/bench.sh --hosts` adds up over the processes of a run, per iteration).
static PUBLISHED: [std::sync::atomic::AtomicU64; 2] = [
    std::sync::atomic::AtomicU64::new(0),
    std::sync::atomic::AtomicU64::new(0),
];

/// (messages, bytes) this process published so far (`Publishers::put`).
pub fn published() -> (u64, u64) {
    use std::sync::atomic::Ordering::Relaxed;
    (PUBLISHED[0].load(Relaxed), PUBLISHED[1].load(Relaxed))
}

/// "published M messages, B MB of payloads": the log line's form of `published`.
pub fn published_line() -> String {
    let (m, b) = published();
    format!(
        "published {m} messages, {:.2} MB of payloads",
        b as f64 / 1e6
    )
}

/// Declared publishers, one per key used more than once: a declared publisher keeps its
/// route, so a put costs no key-expression matching. Reliable, blocking congestion control,
/// no batching (latency first).
#[derive(Default)]
pub struct Publishers {
    by_key: std::collections::HashMap<String, zenoh::pubsub::Publisher<'static>>,
    /// Keys published on once so far, without a publisher of their own.
    once: std::collections::HashSet<String>,
}

impl Publishers {
    /// Publishes on `key`: the first time with the session's own put, from the second on
    /// through a publisher declared for it. A key used once (an agent's final status, a
    /// resend request) then declares nothing: at the end of a 10,000-agent run in 4 hosts
    /// each agent declaring a publisher for its status kept the router busy for about 10 s
    /// with the interests of the declarations (Zenoh warned of their missing `DeclareFinal`).
    pub async fn put(
        &mut self,
        session: &Session,
        key: &str,
        payload: Vec<u8>,
    ) -> Result<(), String> {
        let _busy = crate::watchdog::busy(format!("publishing on {key}"));
        PUBLISHED[0].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        PUBLISHED[1].fetch_add(payload.len() as u64, std::sync::atomic::Ordering::Relaxed);
        if !self.by_key.contains_key(key) {
            if self.once.insert(key.to_string()) {
                return session
                    .put(key, payload)
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .express(true)
                    .await
                    .map_err(|e| format!("cannot publish on {key}: {e}"));
            }
            self.once.remove(key);
            let p = session
                .declare_publisher(key.to_string())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .express(true)
                .await
                .map_err(|e| format!("cannot declare a publisher on {key}: {e}"))?;
            self.by_key.insert(key.to_string(), p);
        }
        self.by_key[key]
            .put(payload)
            .await
            .map_err(|e| format!("cannot publish on {key}: {e}"))
    }
}

/// What one sender publishes in one run: each message in its JSON envelope (schema version,
/// run, sender) through a declared publisher, through the fault layer when one is set.
pub struct Outbox {
    pub session: Session,
    publishers: Publishers,
    run: String,
    from: String,
    faults: Option<crate::faults::FaultLayer>,
    held: Vec<(String, Vec<u8>)>,
    /// The generation every message is stamped with (`Envelope::gen`).
    pub gen: u32,
}

impl Outbox {
    pub fn new(session: Session, run: &str, from: &str) -> Outbox {
        Outbox {
            session,
            publishers: Publishers::default(),
            run: run.to_string(),
            from: from.to_string(),
            faults: None,
            held: Vec::new(),
            gen: 0,
        }
    }

    /// Testing: inject seeded faults into every data message (never into `ctl/*`).
    pub fn with_faults(mut self, layer: Option<crate::faults::FaultLayer>) -> Outbox {
        self.faults = layer;
        self
    }

    pub async fn send<T: serde::Serialize>(&mut self, key: &str, msg: &T) -> Result<(), String> {
        self.send_copy(key, msg, false).await
    }

    /// `send`, marking the payload as a copy sent again on request when `resent`.
    pub async fn send_copy<T: serde::Serialize>(
        &mut self,
        key: &str,
        msg: &T,
        resent: bool,
    ) -> Result<(), String> {
        use crate::faults::Fate;
        let payload = crate::codec::encode_gen(&self.run, &self.from, msg, resent, self.gen);
        let fate = match &mut self.faults {
            Some(f) if !key.contains("/ctl/") => f.fate(key)?,
            _ => Fate::Send,
        };
        match fate {
            Fate::Lose => return Ok(()),
            Fate::Hold => {
                self.held.push((key.to_string(), payload));
                return Ok(());
            }
            Fate::Twice => {
                self.publishers
                    .put(&self.session, key, payload.clone())
                    .await?
            }
            Fate::Send => {}
        }
        self.publishers.put(&self.session, key, payload).await?;
        self.release_held().await
    }

    /// Sends what the fault layer held back (after the next message, or when the process
    /// has sent its burst and waits).
    pub async fn release_held(&mut self) -> Result<(), String> {
        for (key, payload) in std::mem::take(&mut self.held) {
            self.publishers.put(&self.session, &key, payload).await?;
        }
        Ok(())
    }

    /// What the fault layer injected, if it is on.
    pub fn fault_summary(&self) -> Option<String> {
        self.faults.as_ref().map(|f| f.summary())
    }
}
