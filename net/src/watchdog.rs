//! A diagnostic for the whole-deployment restart stall (docs/ARCHITECTURE.md, "Crashes and
//! lost messages"): a thread outside the async runtime logs a warning when the process has
//! been inside one network operation (a publish, a declaration) for more than 5 s. Waiting for
//! input never counts (every wait is bounded and reported by the loop itself), so the warning
//! says the loop itself is blocked, and where.

use std::sync::Mutex;
use std::time::{Duration, Instant};

static CURRENT: Mutex<Option<(String, Instant)>> = Mutex::new(None);

/// While alive, the process is inside `what`.
pub struct Busy(());

pub fn busy(what: impl Into<String>) -> Busy {
    *CURRENT.lock().unwrap_or_else(|e| e.into_inner()) = Some((what.into(), Instant::now()));
    Busy(())
}

impl Drop for Busy {
    fn drop(&mut self) {
        *CURRENT.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

/// Starts the watching thread (once per process).
pub fn start(who: &str) {
    let who = who.to_string();
    let _ = std::thread::Builder::new()
        .name("dscp-watchdog".into())
        .spawn(move || {
            let mut reported: Option<Instant> = None;
            loop {
                std::thread::sleep(Duration::from_secs(1));
                let now = CURRENT.lock().unwrap_or_else(|e| e.into_inner()).clone();
                if let Some((what, since)) = now {
                    if since.elapsed() > Duration::from_secs(5) && reported != Some(since) {
                        tracing::warn!("{who}: blocked for {:?} in {what}", since.elapsed());
                        reported = Some(since);
                    }
                }
            }
        });
}
