//! Unit checks of `dscp-net` (its library has no test harness of its own: compiling it a
//! second time as one took 23 s of a cold build): the resend timer's estimate, bounds and
//! back-off; the fault journal across restarts; files written from many parts.

use common::model::rng::Who;
use common::protocol::wire::{Want, Wanted};
use net::faults::{FaultArgs, FaultLayer};
use net::retransmit::{ResendTimers, WaitSampler, OBSERVATION_BACKSTOP};
use std::time::Duration;

/// More parts than one system call takes (IOV_MAX is 1,024 on Linux), of uneven sizes:
/// the file holds all of them in order, written whole and appended.
#[test]
fn parts_beyond_one_system_call_are_written_whole_and_in_order() {
    let dir = std::env::temp_dir().join(format!("dscp-parts-{}", std::process::id()));
    let path = dir.join("parts.bin");
    let parts: Vec<Vec<u8>> = (0..3000u32)
        .map(|k| vec![(k % 251) as u8; (k % 7) as usize])
        .collect();
    let refs: Vec<&[u8]> = parts.iter().map(|p| &p[..]).collect();
    net::state::save_parts(&path, &refs, false).unwrap();
    net::state::append_parts(&path, &refs, false).unwrap();
    let want: Vec<u8> = parts.concat();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        [&want[..], &want[..]].concat()
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

fn want(what: Wanted) -> Want {
    Want {
        iteration: 1,
        what,
        from: vec![],
    }
}

#[test]
fn rto_follows_the_gaps_of_each_kind_backs_off_and_stays_in_bounds() {
    let ms = Duration::from_millis;
    let mut t = ResendTimers::new(ms(2), ms(1000)).observations_backstopped();
    assert_eq!(t.timeout(), ms(1000), "no gap seen yet: the upper bound");
    assert!(t.at_bound());
    t.waiting_for(Some(&want(Wanted::Relay { round: 1 })));
    for _ in 0..200 {
        t.progress(ms(4), false);
    }
    // Constant gaps: SRTT -> 4 ms, RTTVAR -> 0.
    let rto = t.timeout().as_secs_f64();
    assert!((rto - 0.004).abs() < 1e-4, "{rto}");
    t.backed_off();
    assert!((t.timeout().as_secs_f64() - 2.0 * rto).abs() < 1e-9);
    for _ in 0..30 {
        t.backed_off();
    }
    assert_eq!(t.timeout(), ms(1000));
    assert!(t.at_bound());
    // Karn's rule: a wait ended by a copy sent on request is no sample.
    t.progress(ms(900), true);
    assert!(
        t.timeout() < ms(10),
        "progress resets the back-off; a copy is no sample"
    );
    // A late original is one, censored at the first ask (4 ms): the timeout grows, but
    // not to the 50 ms the wait took.
    t.backed_off();
    t.progress(ms(50), false);
    assert!(
        t.timeout() >= ms(4) && t.timeout() < ms(10),
        "{:?}",
        t.timeout()
    );
    for _ in 0..200 {
        t.progress(ms(4), false);
    }
    // A kind never seen borrows the pooled estimate; its own gaps then decide.
    t.waiting_for(Some(&want(Wanted::Action { step: 0 })));
    assert!(t.timeout() < ms(10));
    for _ in 0..200 {
        t.progress(ms(40), false);
    }
    assert!(t.timeout() > ms(35));
    t.waiting_for(Some(&want(Wanted::Relay { round: 2 })));
    assert!(
        t.timeout() < ms(10),
        "the other kind keeps its own estimate"
    );
    for _ in 0..200 {
        t.progress(Duration::from_micros(10), false);
    }
    assert_eq!(t.timeout(), ms(2), "the lower bound");
    // Step 1's observation (it waits for every agent's update) is a kind of its own, and
    // an observation is waited for OBSERVATION_BACKSTOP times the RTO (the env's
    // request for the missing action is what recovers a lost one).
    t.waiting_for(Some(&want(Wanted::Observation { step: 1 })));
    for _ in 0..200 {
        t.progress(ms(100), false);
    }
    let rto = 0.1 * OBSERVATION_BACKSTOP;
    assert!(
        (t.timeout().as_secs_f64() - rto).abs() < 1e-3,
        "{:?}",
        t.timeout()
    );
    t.waiting_for(Some(&want(Wanted::Observation { step: 5 })));
    for _ in 0..200 {
        t.progress(Duration::from_micros(10), false);
    }
    assert_eq!(
        t.timeout().as_secs_f64(),
        0.002 * OBSERVATION_BACKSTOP,
        "the later steps keep theirs: the lower bound, times the backstop"
    );
    t.waiting_for(Some(&want(Wanted::Relay { round: 2 })));
    assert_eq!(t.timeout(), ms(2), "the backstop is the observations' only");
    // Jittery gaps widen the timeout beyond their mean.
    let mut j = ResendTimers::new(ms(1), ms(1000));
    j.waiting_for(Some(&want(Wanted::Observation { step: 5 })));
    for k in 0..400 {
        j.progress(ms(if k % 2 == 0 { 1 } else { 9 }), false);
    }
    assert!(j.timeout() > ms(15), "{:?}", j.timeout());
    assert!(
        j.timeout() < ms(40),
        "no backstop unless asked for: {:?}",
        j.timeout()
    );
}

/// In bursts, the inputs inside one wait are no samples; the input that changes the wait
/// is one, from the wait's start. Without bursts every gap is.
#[test]
fn waits_in_bursts_are_sampled_from_their_start() {
    let ms = Duration::from_millis;
    let t0 = std::time::Instant::now();
    let step = |k| Some((1, Wanted::Action { step: k }));
    let mut timer = ResendTimers::new(ms(1), ms(1000));
    let mut w = WaitSampler::new(t0, step(0));
    // Three batches of step 0's actions 1 ms apart, 200 ms into the wait: one sample.
    w.progress(&mut timer, true, t0 + ms(200), t0, step(0), false);
    w.progress(&mut timer, true, t0 + ms(201), t0 + ms(200), step(0), false);
    assert!(!timer.sampled(), "no sample inside a wait");
    w.progress(&mut timer, true, t0 + ms(202), t0 + ms(201), step(1), false);
    assert_eq!(timer.pooled_srtt(), Some(0.202));
    let mut gaps = ResendTimers::new(ms(1), ms(1000));
    let mut w = WaitSampler::new(t0, step(0));
    w.progress(&mut gaps, false, t0 + ms(200), t0 + ms(199), step(0), false);
    assert_eq!(gaps.pooled_srtt(), Some(0.001));
}

#[test]
fn the_journal_keeps_exact_counts_across_restarts() {
    let dir = std::env::temp_dir().join(format!("dscp-journal-{}", std::process::id()));
    let path = dir.join("agent-1.faults");
    let args = FaultArgs {
        fault_drop: 0.2,
        fault_duplicate: 0.2,
        fault_delay: 0.2,
        fault_seed: 5,
    };
    let mut first = FaultLayer::new(&args, Who::Agent(1))
        .with_journal(&path, false)
        .unwrap();
    for _ in 0..500 {
        first.fate("dscp/r/edge/1/2/mix").unwrap();
    }
    let counts = (first.lost, first.duplicated, first.delayed);
    assert!(
        counts.0 > 50 && counts.1 > 20 && counts.2 > 50,
        "{counts:?}"
    );
    drop(first); // killed: only the journal survives
    let mut again = FaultLayer::new(&args, Who::Agent(1))
        .with_journal(&path, true)
        .unwrap();
    assert_eq!((again.lost, again.duplicated, again.delayed), counts);
    again.fate("dscp/r/edge/1/2/mix").unwrap();
    let more = again.lost + again.duplicated + again.delayed;
    let text = std::fs::read_to_string(&path).unwrap();
    assert_eq!(text.lines().count() as u64, more);
    let fresh = FaultLayer::new(&args, Who::Agent(1))
        .with_journal(&path, false)
        .unwrap();
    assert_eq!(fresh.lost + fresh.duplicated + fresh.delayed, 0);
    assert_eq!(std::fs::read_to_string(&path).unwrap(), "");
    let _ = std::fs::remove_dir_all(dir);
}
