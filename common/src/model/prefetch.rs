//! Cache prefetch hints, for the in-process runner. At N = 10,000 agents an env step visits
//! every agent once, so each agent's lines are cold when its observation arrives; the runner
//! knows the next deliveries and starts loading their lines early (`sim`).
//!
//! A prefetch reads no value and changes none, so the runs stay bit-identical. This module
//! is the crate's only `unsafe`: the x86_64 intrinsic is an `unsafe fn`.
#![allow(unsafe_code)]

/// Starts loading the cache line holding `p` (any address: a prefetch never faults).
#[inline(always)]
pub(crate) fn line<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `prefetcht0` is a hint. It dereferences nothing (no fault, whatever `p` is)
    // and SSE, which it needs, is part of the x86_64 baseline.
    unsafe {
        core::arch::x86_64::_mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T0 }>(p.cast())
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Every line of `*r`.
#[inline(always)]
pub(crate) fn lines_of<T>(r: &T) {
    let start = (r as *const T).cast::<u8>();
    let size = std::mem::size_of::<T>();
    for offset in (0..size).step_by(64) {
        line(start.wrapping_add(offset));
    }
    if size > 0 {
        line(start.wrapping_add(size - 1));
    }
}
