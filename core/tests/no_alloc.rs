//! `Prepared::apply` and `Steerer::apply` allocate nothing on success (after preparing).
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use steermap::manifest::{Aggregation, Method};
use steermap::nn::Strategy;
use steermap::{ArtifactBuilder, Prepared, Steerer};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Every search strategy (the prefilters, the blocked GEMM, brute force).
const ALL: [Strategy; 5] = [
    Strategy::Auto,
    Strategy::AutoF32,
    Strategy::QuantFilter,
    Strategy::GemvFilter,
    Strategy::BruteForce,
];

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn apply_does_not_allocate() {
    apply_on_a_fresh_thread_does_not_allocate();
    let d = 96;
    let n = 300;
    let mut state = 11u64;
    let mut rnd = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    for (method, agg) in [
        (Method::Dimas, Aggregation::PerToken),
        (Method::Dimas, Aggregation::TokenMean),
        (Method::MeanDifference, Aggregation::Majority),
        (Method::Regression, Aggregation::TokenMean),
        (Method::Regression, Aggregation::PerToken),
    ] {
        let mut b = ArtifactBuilder::new(method, d, 2, &[0, 2, 3]);
        b.manifest_mut().gate.aggregation = agg;
        for m in 0..2 {
            b.gate(m, vec![0.0; d], 1.0);
            match method {
                Method::Dimas => {
                    let s: Vec<f32> = (0..n * d).map(|_| rnd()).collect();
                    let y: Vec<f32> = (0..n * d).map(|_| rnd()).collect();
                    b.dimas(m, s, y);
                }
                Method::MeanDifference => {
                    b.shift(m, vec![0.5; d]);
                }
                Method::Regression => {
                    b.regression(m, vec![0.5; d], 0.0, 1.0);
                }
            }
        }
        let artifact = b.build().unwrap();
        // The shared runtime with a caller-owned scratch.
        let prepared = Prepared::new(&artifact);
        let mut scratch = prepared.scratch();
        let mut h: Vec<f32> = (0..5 * d).map(|_| rnd()).collect();
        let before = ALLOCS.load(Ordering::SeqCst);
        for m in [0, 1, 0, 1] {
            let steered = prepared.apply(&mut scratch, m, &mut h, 5, 0.5).unwrap();
            assert_eq!(steered.len(), 3);
        }
        assert_eq!(
            ALLOCS.load(Ordering::SeqCst) - before,
            0,
            "{method:?} {agg:?} Prepared::apply allocated"
        );
        // The blocked batch path (one GEMM over every steered token of every call).
        let mut prepared = prepared;
        for strategy in ALL {
            prepared.set_nn_strategy(strategy);
            let calls = 8;
            let mut scratch = prepared.scratch_for_batch(calls);
            let mut blocks: Vec<f32> = (0..calls * 5 * d).map(|_| rnd()).collect();
            let before = ALLOCS.load(Ordering::SeqCst);
            for m in [0, 1, 0, 1] {
                let steered = prepared
                    .apply_batch(&mut scratch, m, &mut blocks, calls, 5, 0.5)
                    .unwrap();
                assert_eq!(steered.len(), 3 * calls);
                let _ = prepared.apply(&mut scratch, m, &mut blocks[..5 * d], 5, 1.0);
            }
            assert_eq!(
                ALLOCS.load(Ordering::SeqCst) - before,
                0,
                "{method:?} {agg:?} {strategy:?} Prepared::apply_batch allocated"
            );
        }
        let mut s = Steerer::new(&artifact);
        for strategy in ALL {
            s.set_nn_strategy(strategy);
            let mut h: Vec<f32> = (0..5 * d).map(|_| rnd()).collect();
            let before = ALLOCS.load(Ordering::SeqCst);
            for m in [0, 1, 0, 1] {
                let steered = s.apply(m, &mut h, 5, 0.5).unwrap();
                assert_eq!(steered.len(), 3);
                let _ = s.apply(m, &mut h, 5, 1.0).unwrap();
            }
            assert_eq!(
                ALLOCS.load(Ordering::SeqCst) - before,
                0,
                "{method:?} {agg:?} {strategy:?} allocated"
            );
        }
    }
}

/// Called from the single test below (the allocation counter is global, so the checks must not
/// run concurrently).
fn apply_on_a_fresh_thread_does_not_allocate() {
    let d = 64;
    let n = 200;
    let rows: Vec<f32> = (0..n * d)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
        .collect();
    let mut b = ArtifactBuilder::new(Method::Dimas, d, 1, &[0]);
    b.gate(0, vec![0.0; d], 1.0).dimas(0, rows.clone(), rows);
    let mut s = Steerer::new(&b.build().unwrap());
    std::thread::scope(|scope| {
        scope
            .spawn(|| {
                let mut h: Vec<f32> = (0..d).map(|i| i as f32 / 64.0).collect();
                for strategy in ALL {
                    s.set_nn_strategy(strategy);
                    let before = ALLOCS.load(Ordering::SeqCst);
                    s.apply(0, &mut h, 1, 0.5).unwrap();
                    assert_eq!(ALLOCS.load(Ordering::SeqCst) - before, 0, "{strategy:?}");
                }
            })
            .join()
            .unwrap();
    });
}
