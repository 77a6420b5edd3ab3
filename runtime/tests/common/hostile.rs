//! Shared machinery for the hostile-input tests: an allocation guard, byte mutators for valid files, and a
//! seeded proptest runner that counts how many inputs each reader accepted and rejected.
//!
//! Include with `#[path = "common/hostile.rs"] mod hostile;` from a test binary; it installs the guard as
//! that binary's global allocator, so no test in such a binary may legitimately allocate more than
//! [`ALLOCATION_LIMIT`] in one piece.
#![allow(dead_code)]

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Largest single allocation any reader may make on hostile input. The readers under test get files of at
/// most a few KB, so anything near this means a size was taken from a header without checking it.
pub const ALLOCATION_LIMIT: usize = 256 << 20;

/// Refuses (returns null, which makes Rust abort the process with "memory allocation of N bytes failed")
/// every request above [`ALLOCATION_LIMIT`], and records the largest request seen. A refusal, not a panic,
/// because unwinding out of an allocator is undefined behaviour; the aborted test binary fails the run.
pub struct Guard;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

impl Guard {
    fn admit(size: usize) -> bool {
        LARGEST.fetch_max(size, Ordering::Relaxed);
        size <= ALLOCATION_LIMIT
    }
}

unsafe impl GlobalAlloc for Guard {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !Guard::admit(layout.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !Guard::admit(layout.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if !Guard::admit(new_size) {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GUARD: Guard = Guard;

/// The largest single allocation requested so far in this test binary.
pub fn largest_allocation() -> usize {
    LARGEST.load(Ordering::Relaxed)
}

/// Cases per target: `LMSC_FUZZ_CASES` overrides the CI default (for long local runs).
pub fn cases(default: u32) -> u32 {
    std::env::var("LMSC_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A runner with a fixed seed (CI failures reproduce), `LMSC_FUZZ_SEED` picks another one, and no
/// regression files written into the source tree.
pub fn runner(cases: u32) -> TestRunner {
    let seed: u64 = std::env::var("LMSC_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0x4c4d_5343);
    let mut bytes = [0u8; 32];
    for (i, b) in bytes.iter_mut().enumerate() {
        *b = (seed.rotate_left(i as u32 * 8) & 0xff) as u8 ^ i as u8;
    }
    let config = Config {
        cases,
        failure_persistence: None,
        max_shrink_iters: 2000,
        ..Config::default()
    };
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &bytes))
}

/// What a reader did with the inputs of one target.
#[derive(Default)]
pub struct Tally {
    pub accepted: AtomicUsize,
    pub rejected: AtomicUsize,
}

impl Tally {
    /// Counts one outcome; an error must carry a message (a clean, explained rejection).
    pub fn record<T>(&self, r: &lmsc_runtime::Result<T>) -> Result<(), TestCaseError> {
        match r {
            Ok(_) => {
                self.accepted.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                let msg = format!("{e:#}");
                prop_assert!(!msg.trim().is_empty(), "an error without a message");
                self.rejected.fetch_add(1, Ordering::Relaxed);
            }
        }
        Ok(())
    }

    /// Prints the figures (visible with `--nocapture`) and checks every case ran.
    pub fn report(&self, target: &str, cases: u32) {
        let (a, r) = (
            self.accepted.load(Ordering::Relaxed),
            self.rejected.load(Ordering::Relaxed),
        );
        eprintln!(
            "fuzz {target}: {} inputs, {a} accepted, {r} rejected with an error, 0 panics; largest \
             allocation in this binary so far {} bytes",
            a + r,
            largest_allocation()
        );
        assert!(
            a + r >= cases as usize,
            "{target}: only {} of {cases} cases ran",
            a + r
        );
    }
}

/// One edit to a valid file.
#[derive(Clone, Debug)]
pub enum Mutation {
    Truncate(usize),
    Extend(Vec<u8>),
    FlipBit(usize, u8),
    SetByte(usize, u8),
    Insert(usize, Vec<u8>),
    Remove(usize, usize),
    /// Overwrites 4 or 8 bytes with an extreme integer (a huge declared size, a negative count).
    Extreme(usize, u64, bool),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let extreme = prop_oneof![
        Just(u64::MAX),
        Just(u32::MAX as u64),
        Just(1u64 << 31),
        Just(1u64 << 63),
        Just(0),
        any::<u64>()
    ];
    prop_oneof![
        any::<usize>().prop_map(Mutation::Truncate),
        prop::collection::vec(any::<u8>(), 1..64).prop_map(Mutation::Extend),
        (any::<usize>(), 0u8..8).prop_map(|(p, b)| Mutation::FlipBit(p, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(p, v)| Mutation::SetByte(p, v)),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(p, v)| Mutation::Insert(p, v)),
        (any::<usize>(), 1usize..32).prop_map(|(p, n)| Mutation::Remove(p, n)),
        (any::<usize>(), extreme, any::<bool>()).prop_map(|(p, v, w)| Mutation::Extreme(p, v, w)),
    ]
}

/// Applies `edits` in order; positions wrap around the current length.
pub fn mutate(mut bytes: Vec<u8>, edits: &[Mutation]) -> Vec<u8> {
    for m in edits {
        let n = bytes.len();
        match m {
            Mutation::Truncate(at) => bytes.truncate(at % (n + 1)),
            Mutation::Extend(v) => bytes.extend_from_slice(v),
            Mutation::FlipBit(p, b) if n > 0 => bytes[p % n] ^= 1 << b,
            Mutation::SetByte(p, v) if n > 0 => bytes[p % n] = *v,
            Mutation::Insert(p, v) => {
                let at = p % (n + 1);
                bytes.splice(at..at, v.iter().copied());
            }
            Mutation::Remove(p, len) if n > 0 => {
                let at = p % n;
                bytes.drain(at..(at + len).min(n));
            }
            Mutation::Extreme(p, v, wide) => {
                let w = if *wide { 8 } else { 4 };
                if n >= w {
                    let at = p % (n - w + 1);
                    bytes[at..at + w].copy_from_slice(&v.to_le_bytes()[..w]);
                }
            }
            _ => {}
        }
    }
    bytes
}

/// Hostile file contents: arbitrary bytes (up to `max_random` of them), or one of `valid` with 1-4 edits.
pub fn hostile_bytes(valid: Vec<Vec<u8>>, max_random: usize) -> impl Strategy<Value = Vec<u8>> {
    let mutated = (
        prop::sample::select(valid),
        prop::collection::vec(mutation(), 1..5),
    )
        .prop_map(|(base, edits)| mutate(base, &edits));
    prop_oneof![
        1 => prop::collection::vec(any::<u8>(), 0..max_random),
        3 => mutated,
    ]
}

/// Hostile text: arbitrary strings, or valid text with tokens replaced by absurd numbers and garbage.
pub fn hostile_text(valid: Vec<String>) -> impl Strategy<Value = String> {
    let token = prop_oneof![
        Just("NaN".to_string()),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("infinity".to_string()),
        Just("1e999".to_string()),
        Just("-1e309".to_string()),
        Just("1e-400".to_string()),
        Just("0x10".to_string()),
        Just("1,5".to_string()),
        Just("".to_string()),
        Just(":".to_string()),
        Just("Tr:".to_string()),
        Just("\u{0}".to_string()),
        Just("18446744073709551616".to_string()),
        any::<f64>().prop_map(|v| format!("{v:e}")),
        any::<f64>().prop_map(|v| v.to_string()),
        "\\PC{0,12}",
    ];
    let edited = (
        prop::sample::select(valid),
        prop::collection::vec((any::<usize>(), token, any::<bool>()), 1..6),
    )
        .prop_map(|(base, edits)| {
            let mut toks: Vec<String> = base.split(' ').map(str::to_string).collect();
            for (at, t, insert) in edits {
                let at = at % toks.len().max(1);
                if insert || toks.is_empty() {
                    toks.insert(at, t);
                } else {
                    toks[at] = t;
                }
            }
            toks.join(" ")
        });
    prop_oneof![
        1 => "\\PC{0,200}",
        1 => prop::collection::vec("[0-9eE.+\\- \n\t:a-zA-Z]{0,40}", 0..8).prop_map(|l| l.join("\n")),
        4 => edited,
    ]
}

/// Writes one case's file. Removes it first: rewriting a file in place by truncation makes ext4 flush it
/// on close (its `auto_da_alloc` heuristic), which costs milliseconds per case.
pub fn write_case(path: &std::path::Path, bytes: &[u8]) {
    let _ = std::fs::remove_file(path);
    std::fs::write(path, bytes).unwrap();
}
