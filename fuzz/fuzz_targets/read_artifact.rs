//! Feeds arbitrary bytes to `Artifact::from_bytes`; on success runs deep validation, checks the
//! artifact round-trips, prepares a `Steerer` and applies every step to blocks derived from the
//! input (errors leave the block unchanged). The comparison with the `safetensors` crate is the
//! `differential_reader` target.
#![no_main]

use libfuzzer_sys::fuzz_target;
use steermap::{Artifact, Steerer};

fuzz_target!(|data: &[u8]| {
    let Ok(artifact) = Artifact::from_bytes(data) else {
        return;
    };
    // "steermap accepts ⇒ the safetensors crate accepts" lives in `differential_reader`, on the
    // inputs where it holds under format 1.0 and 1.1 alike (1.1 reads `-0` in `shape` as the
    // integer 0, which the crate rejects: vector `negative-zero-integers`).
    let _ = artifact.validate_deep();
    let bytes = artifact
        .to_bytes()
        .expect("a valid artifact can be written");
    let again = Artifact::from_bytes(&bytes).expect("written artifacts read back");
    assert_eq!(again.manifest(), artifact.manifest());
    let mut steerer = Steerer::new(&artifact);
    let d = steerer.hidden_size();
    let n_tokens = steerer.tokens().iter().max().map_or(1, |t| t + 1);
    let Some(len) = n_tokens.checked_mul(d).filter(|&l| l <= 1 << 22) else {
        return;
    };
    // Derive block values and α from the input bytes.
    let mut block: Vec<f32> = (0..len)
        .map(|i| {
            let b = data.get(i % data.len().max(1)).copied().unwrap_or(0);
            (f32::from(b) - 128.0) / 16.0
        })
        .collect();
    let alpha = f32::from(data.last().copied().unwrap_or(0)) / 255.0;
    for m in 0..steerer.num_steps() {
        let before = block.clone();
        match steerer.apply(m, &mut block, n_tokens, alpha) {
            Ok(steered) => {
                assert!(steered.windows(2).all(|w| w[0] < w[1]));
                assert!(block.iter().all(|v| !v.is_nan()));
            }
            Err(_) => assert_eq!(block, before),
        }
    }
    // Errors leave the block unchanged.
    let before = block.clone();
    assert!(
        steerer
            .apply(steerer.num_steps(), &mut block, n_tokens, alpha)
            .is_err()
    );
    assert!(steerer.apply(0, &mut block, n_tokens, 2.0).is_err());
    assert_eq!(block, before);
});
