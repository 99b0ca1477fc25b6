//! One `Prepared` runtime serves several threads (each with its own `Scratch`) and gives exactly
//! the single-threaded results.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use steermap::manifest::Method;
use steermap::synth::{self, GateMode, Rng};
use steermap::{Prepared, Steerer};

#[test]
fn two_threads_share_one_prepared_runtime() {
    let (n, d, steps) = (300, 64, 3);
    let artifact = synth::dimas(n, d, steps, &[0, 2], 7, GateMode::Mixed)
        .build()
        .unwrap();
    assert_eq!(artifact.manifest().method, Method::Dimas);
    let n_tokens = 3;
    let mut rng = Rng::new(99);
    let blocks: Vec<Vec<f32>> = (0..24)
        .map(|_| (0..n_tokens * d).map(|_| 2.0 * rng.uniform()).collect())
        .collect();

    // Single-threaded reference with the owned wrapper.
    let mut single = Steerer::new(&artifact);
    let expected: Vec<(Vec<f32>, Vec<usize>)> = blocks
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let mut h = b.clone();
            let steered = single.apply(i % steps, &mut h, n_tokens, 0.7).unwrap();
            (h, steered.to_vec())
        })
        .collect();
    assert!(
        expected.iter().any(|(_, s)| !s.is_empty()),
        "the gate never fired"
    );
    assert!(
        expected.iter().any(|(_, s)| s.is_empty()),
        "the gate always fired"
    );

    let prepared = Prepared::new(&artifact);
    let run = |offset: usize| {
        let mut scratch = prepared.scratch();
        // Each thread walks the blocks in its own order, so the threads interleave.
        (0..blocks.len())
            .map(|k| (k * 5 + offset) % blocks.len())
            .map(|i| {
                let mut h = blocks[i].clone();
                let steered = prepared
                    .apply(&mut scratch, i % steps, &mut h, n_tokens, 0.7)
                    .unwrap()
                    .to_vec();
                (i, h, steered)
            })
            .collect::<Vec<_>>()
    };
    let results = std::thread::scope(|s| {
        let a = s.spawn(|| run(0));
        let b = s.spawn(|| run(3));
        [a.join().unwrap(), b.join().unwrap()]
    });
    for per_thread in results {
        assert_eq!(per_thread.len(), blocks.len());
        for (i, h, steered) in per_thread {
            let (want_h, want_s) = &expected[i];
            assert_eq!(&steered, want_s, "block {i}");
            assert!(
                h.iter()
                    .zip(want_h)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "block {i} differs"
            );
        }
    }
}
