//! Keyed random streams: every draw of a run comes from a stream named by
//! (seed, who, iteration), so any iteration can be replayed exactly after a crash, in any
//! process, in any order. There is no global RNG anywhere in the core.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The owner of a stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Who {
    /// The environment: initial state s_0 ~ rho, the horizons T1 and T2, stochastic transitions.
    Env,
    /// Agent i: its actions a_{i,tau} during iteration t.
    Agent(usize),
    /// Seeded generators of scenario data (random geometric graphs).
    Graph,
    /// Seeded environment parameters (channel gains of power control).
    EnvParams,
}

impl Who {
    fn code(self) -> u64 {
        match self {
            Who::Env => 1,
            Who::Graph => 2,
            Who::EnvParams => 3,
            Who::Agent(i) => 0x100 + i as u64,
        }
    }
}

/// The random stream keyed by (seed, who, iteration).
pub type Stream = ChaCha8Rng;

/// The stream for (seed, who, iteration). The key is spread over the 256-bit ChaCha seed by
/// SplitMix64, so neighbouring keys give unrelated streams.
pub fn stream(seed: u64, who: Who, iteration: u64) -> Stream {
    let mut state = seed ^ 0x6a09_e667_f3bc_c909;
    let mut key = [0u8; 32];
    let words = [
        splitmix(&mut state),
        splitmix(&mut state) ^ who.code(),
        iteration,
        0xd5c9_0000,
    ];
    let mut h = 0u64;
    for (chunk, w) in key.chunks_mut(8).zip(words) {
        h = splitmix(&mut (h ^ w ^ state));
        chunk.copy_from_slice(&h.to_le_bytes());
    }
    ChaCha8Rng::from_seed(key)
}

fn splitmix(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A draw from Geom(p) on {0, 1, 2, ...}: P(T = k) = (1-p)^k p, by inversion, given
/// ln(1-p). T1 ~ Geom(1-gamma) has ln(1-p) = ln(gamma); T2 ~ Geom(1-gamma^{1/2}) has
/// ln(gamma)/2 (scenarios.md section 2).
pub fn geometric(rng: &mut Stream, ln_one_minus_p: f64) -> u64 {
    // u in (0, 1]: P(floor(ln u / ln q) >= k) = P(u <= q^k) = q^k.
    let u = 1.0 - rng.random::<f64>();
    let t = (u.ln() / ln_one_minus_p).floor();
    if t.is_finite() && t < 1e15 {
        t as u64
    } else {
        u64::MAX / 4
    }
}

/// Index drawn from a probability vector (inverse CDF, one uniform draw).
pub fn categorical(rng: &mut Stream, probs: &[f64]) -> usize {
    let u = rng.random::<f64>();
    let mut acc = 0.0;
    for (k, &p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return k;
        }
    }
    // Rounding left the sum just below 1: the last action with positive probability.
    probs.iter().rposition(|&p| p > 0.0).unwrap_or(0)
}

/// One draw from a finite distribution given as (outcome, probability) pairs. A single
/// outcome uses no randomness, so deterministic models consume nothing from the stream.
pub fn sample_outcome(rng: &mut Stream, dist: &[(usize, f64)]) -> usize {
    outcome(|| rng.random::<f64>(), dist)
}

/// The outcome of `dist` for the uniform `u()`, which is taken only when there is a choice
/// (a sure outcome uses no draw): how every random outcome of an environment is drawn, from
/// a stream (`sample_outcome`) or from a served model's given uniforms.
pub fn outcome(u: impl FnOnce() -> f64, dist: &[(usize, f64)]) -> usize {
    if dist.len() == 1 {
        return dist[0].0;
    }
    inverse_cdf(u(), dist)
}

/// The outcome of uniform u in [0, 1) by inverse CDF over the pairs in order (the one
/// definition, shared with served models: `served::reference_answer`).
pub fn inverse_cdf(u: f64, dist: &[(usize, f64)]) -> usize {
    let mut acc = 0.0;
    for &(o, p) in dist {
        acc += p;
        if u < acc {
            return o;
        }
    }
    dist.last().map(|d| d.0).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_keyed() {
        let draw = |s, w, t| stream(s, w, t).random::<u64>();
        assert_eq!(draw(1, Who::Env, 5), draw(1, Who::Env, 5));
        assert_ne!(draw(1, Who::Env, 5), draw(1, Who::Env, 6));
        assert_ne!(draw(1, Who::Env, 5), draw(2, Who::Env, 5));
        assert_ne!(draw(1, Who::Agent(0), 5), draw(1, Who::Agent(1), 5));
        assert_ne!(draw(1, Who::Agent(0), 5), draw(1, Who::Env, 5));
    }

    #[test]
    fn geometric_has_the_right_law() {
        // Geom(1 - gamma) on {0,1,...}: mean gamma/(1-gamma), P(T = 0) = 1 - gamma.
        let gamma: f64 = 0.9;
        let mut rng = stream(7, Who::Env, 0);
        let m = 200_000;
        let (mut sum, mut zeros) = (0.0, 0usize);
        for _ in 0..m {
            let t = geometric(&mut rng, gamma.ln());
            sum += t as f64;
            zeros += (t == 0) as usize;
        }
        let mean = sum / m as f64;
        let sd = (gamma.sqrt() / (1.0 - gamma)) / (m as f64).sqrt();
        assert!((mean - 9.0).abs() < 5.0 * sd, "mean {mean}");
        let p0 = zeros as f64 / m as f64;
        assert!(
            (p0 - 0.1).abs() < 5.0 * (0.09f64 / m as f64).sqrt(),
            "P(T=0) = {p0}"
        );
    }
}
