//! Serde for arrays of f64 (`#[serde(with = "crate::model::f64_bytes")]`): a sequence of numbers in
//! human-readable formats (JSON: the wire and the single-agent checkpoints, unchanged), and
//! the numbers' little-endian bytes in binary ones (the MessagePack host checkpoints). An
//! agent host encodes every agent's state each iteration; as one byte string an array costs
//! one copy instead of a marker and a conversion per number, and 8 bytes a number, not 9.
//! Both forms are read back in either format (files written before this are a sequence).

use serde::de::{self, SeqAccess, Visitor};
use serde::{Deserializer, Serializer};

pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
    if s.is_human_readable() {
        return s.collect_seq(v);
    }
    // (Filled in place: a push per number would check the capacity each time.)
    let mut bytes = vec![0u8; 8 * v.len()];
    for (b, x) in bytes.chunks_exact_mut(8).zip(v) {
        b.copy_from_slice(&x.to_le_bytes());
    }
    s.serialize_bytes(&bytes)
}

pub fn deserialize<'de, D: Deserializer<'de>, T: From<Vec<f64>>>(d: D) -> Result<T, D::Error> {
    d.deserialize_any(F64s).map(T::from)
}

struct F64s;

impl<'de> Visitor<'de> for F64s {
    type Value = Vec<f64>;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an array of numbers, or their little-endian bytes")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f64>, A::Error> {
        let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0));
        while let Some(x) = seq.next_element::<f64>()? {
            v.push(x);
        }
        Ok(v)
    }

    fn visit_bytes<E: de::Error>(self, b: &[u8]) -> Result<Vec<f64>, E> {
        if !b.len().is_multiple_of(8) {
            return Err(E::custom(format!(
                "{} bytes are not a whole number of f64s (8 bytes each)",
                b.len()
            )));
        }
        Ok(b.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    #[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug)]
    struct Holder {
        #[serde(with = "super")]
        v: Vec<f64>,
    }

    /// Every bit survives (NaN payloads, -0.0, subnormals) in MessagePack, where the array is
    /// one byte string; JSON keeps its array of numbers.
    #[test]
    fn arrays_of_f64_round_trip_bit_for_bit_and_json_is_unchanged() {
        let v = vec![1.5, -0.0, f64::MIN_POSITIVE / 3.0, 1e300, -2.0f64.powi(-60)];
        let h = Holder { v: v.clone() };
        let bytes = rmp_serde::to_vec_named(&h).unwrap();
        assert!(bytes.len() < 8 + 8 * v.len() + 4, "{} bytes", bytes.len());
        let back: Holder = rmp_serde::from_slice(&bytes).unwrap();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.v), bits(&v));
        let json = serde_json::to_string(&h).unwrap();
        assert_eq!(
            json,
            serde_json::to_string(&serde_json::json!({ "v": v })).unwrap()
        );
        assert_eq!(serde_json::from_str::<Holder>(&json).unwrap(), h);
        // A file of before: the array as a MessagePack sequence of numbers.
        let old = rmp_serde::to_vec_named(&serde_json::json!({ "v": v })).unwrap();
        assert_eq!(rmp_serde::from_slice::<Holder>(&old).unwrap(), h);
        // Bytes that are no whole number of f64s: an error that says so.
        #[derive(serde::Serialize)]
        struct Raw<'a> {
            v: Bytes<'a>,
        }
        let bad = rmp_serde::to_vec_named(&Raw {
            v: Bytes(&[0u8; 12]),
        })
        .unwrap();
        let e = rmp_serde::from_slice::<Holder>(&bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains("12 bytes"), "{e}");
    }

    /// A MessagePack byte string.
    struct Bytes<'a>(&'a [u8]);
    impl serde::Serialize for Bytes<'_> {
        fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            s.serialize_bytes(self.0)
        }
    }
}
