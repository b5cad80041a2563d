//! Mutations of a JSON payload: at the byte level (a byte changed, the payload cut, a byte
//! removed, a piece repeated, a token made extreme) and at the value level (one node of the
//! parsed document replaced: a number made extreme, an array cut or grown, a field removed
//! or added, a value of another type). Byte mutants test the decoder; value mutants are
//! mostly well-formed JSON and reach the checks behind it (lengths, ranges, senders).

use rand::Rng;
use serde_json::Value;

/// Tokens that stand in for a number: out of range, non-finite (not JSON), of another type.
const EXTREME: [&str; 12] = [
    "-1",
    "0",
    "1e400",
    "-1e400",
    "NaN",
    "18446744073709551616",
    "4294967296",
    "null",
    "\"x\"",
    "[]",
    "{}",
    "-0.0",
];

/// One to five mutations of `bytes`, at the byte level or the value level (half each).
pub fn mutate(rng: &mut impl Rng, bytes: &[u8]) -> Vec<u8> {
    if rng.random_bool(0.5) {
        if let Ok(mut v) = serde_json::from_slice::<Value>(bytes) {
            for _ in 0..rng.random_range(1..3) {
                mutate_value(rng, &mut v);
            }
            return serde_json::to_vec(&v).expect("a JSON value serialises");
        }
    }
    let mut b = bytes.to_vec();
    for _ in 0..rng.random_range(1..6) {
        mutate_bytes(rng, &mut b);
    }
    b
}

fn mutate_bytes(rng: &mut impl Rng, b: &mut Vec<u8>) {
    if b.is_empty() {
        b.extend_from_slice(EXTREME[rng.random_range(0..EXTREME.len())].as_bytes());
        return;
    }
    let k = rng.random_range(0..b.len());
    match rng.random_range(0..5) {
        0 => b[k] = rng.random_range(32..127),
        1 => b.truncate(k),
        2 => {
            b.remove(k);
        }
        3 => {
            let piece = b[k..(k + rng.random_range(1..64)).min(b.len())].to_vec();
            b.splice(k..k, piece);
        }
        _ => {
            // The token at k (a number, a word) replaced by an extreme one.
            let end = (k..b.len())
                .find(|&i| !(b[i].is_ascii_alphanumeric() || b"-+.".contains(&b[i])))
                .unwrap_or(b.len());
            let token = EXTREME[rng.random_range(0..EXTREME.len())];
            b.splice(k..end.max(k), token.bytes());
        }
    }
}

/// Replaces one node of `v`, chosen uniformly over all nodes.
fn mutate_value(rng: &mut impl Rng, v: &mut Value) {
    let nodes = count(v);
    let target = rng.random_range(0..nodes);
    let mut seen = 0;
    visit(v, target, &mut seen, rng);
}

fn count(v: &Value) -> usize {
    1 + match v {
        Value::Array(a) => a.iter().map(count).sum(),
        Value::Object(o) => o.values().map(count).sum(),
        _ => 0,
    }
}

fn visit(v: &mut Value, target: usize, seen: &mut usize, rng: &mut impl Rng) -> bool {
    if *seen == target {
        replace(v, rng);
        return true;
    }
    *seen += 1;
    match v {
        Value::Array(a) => a.iter_mut().any(|x| visit(x, target, seen, rng)),
        Value::Object(o) => o.values_mut().any(|x| visit(x, target, seen, rng)),
        _ => false,
    }
}

fn replace(v: &mut Value, rng: &mut impl Rng) {
    let number = |rng: &mut dyn rand::RngCore| -> Value {
        let pick = [
            serde_json::json!(-1),
            serde_json::json!(0),
            serde_json::json!(1),
            serde_json::json!(u64::MAX),
            serde_json::json!(u32::MAX as u64 + 1),
            serde_json::json!(f64::MAX),
            serde_json::json!(-f64::MAX),
            serde_json::json!(-0.0),
            serde_json::json!(5e-324),
            serde_json::json!(0.5),
        ];
        pick[rng.random_range(0..pick.len())].clone()
    };
    match v {
        Value::Array(a) if !a.is_empty() && rng.random_bool(0.6) => match rng.random_range(0..3) {
            0 => a.truncate(rng.random_range(0..a.len())),
            1 => {
                let x = a[rng.random_range(0..a.len())].clone();
                let k = rng.random_range(0..=a.len());
                a.insert(k, x);
            }
            _ => a.clear(),
        },
        Value::Object(o) if !o.is_empty() && rng.random_bool(0.6) => {
            let keys: Vec<String> = o.keys().cloned().collect();
            let k = &keys[rng.random_range(0..keys.len())];
            if rng.random_bool(0.5) {
                o.remove(k);
            } else {
                o.insert("unexpected".into(), Value::Bool(true));
            }
        }
        Value::Number(n) if rng.random_bool(0.8) => {
            // Near the value (off by one, doubled, negated) or extreme.
            *v = match (n.as_u64(), rng.random_range(0..4)) {
                (Some(u), 0) => serde_json::json!(u + 1),
                (Some(u), 1) => serde_json::json!(u.saturating_sub(1)),
                (Some(u), 2) => serde_json::json!(u.saturating_mul(2) + 7),
                _ => number(rng),
            };
        }
        _ => {
            *v = match rng.random_range(0..6) {
                0 => Value::Null,
                1 => Value::Bool(rng.random_bool(0.5)),
                2 => Value::String("x".into()),
                3 => Value::Array(vec![]),
                4 => Value::Object(Default::default()),
                _ => number(rng),
            }
        }
    }
}
