//! The native generator of the "random" initialisation when the caller gives no draws.
//!
//! A fixed, documented generator (not numpy's): SplitMix64 (Steele, Lea & Flood 2014) on the
//! seed, uniforms `(x >> 11) * 2^-53` in [0, 1), and standard normals by the Box–Muller
//! transform (both values of a pair used, cosine first). Its stream is part of this crate's
//! behaviour: the same seed gives the same draws on every platform and version. The Python
//! wrapper instead draws with numpy exactly as POT does and passes the result in.

#[derive(Debug, Clone)]
pub(crate) struct NormalStream {
    state: u64,
    spare: Option<f64>,
}

impl NormalStream {
    pub(crate) fn new(seed: u64) -> Self {
        NormalStream {
            state: seed,
            spare: None,
        }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// One standard normal draw.
    pub(crate) fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        // 1 - U lies in (0, 1], so its log is finite.
        let radius = (-2.0 * (1.0 - self.uniform()).ln()).sqrt();
        let angle = std::f64::consts::TAU * self.uniform();
        self.spare = Some(radius * angle.sin());
        radius * angle.cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_plausible_moments() {
        let mut a = NormalStream::new(49);
        let mut b = NormalStream::new(49);
        let xs: Vec<f64> = (0..20_000).map(|_| a.normal()).collect();
        let ys: Vec<f64> = (0..20_000).map(|_| b.normal()).collect();
        assert_eq!(xs, ys);
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / xs.len() as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
        let mut c = NormalStream::new(50);
        assert_ne!(xs[0], c.normal());
    }
}
