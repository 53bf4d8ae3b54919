//! A deterministic PRNG and keyed hashing owned by this crate, so frames never change with a
//! dependency upgrade. Every random quantity is a pure function of (seed, stream, keys...).

/// SplitMix64 finaliser: a bijective 64-bit mixer.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of a key tuple (order matters).
#[inline]
pub fn hash(keys: &[u64]) -> u64 {
    let mut h = 0x243F_6A88_85A3_08D3u64;
    for &k in keys {
        h = mix64(h ^ k);
    }
    h
}

/// Uniform in [0, 1) from the top 24 bits of a hash.
#[inline]
pub fn unit_f32(h: u64) -> f32 {
    (h >> 40) as f32 * (1.0 / 16_777_216.0)
}

/// Approximately standard normal (sum of four 16-bit uniforms, Irwin-Hall), from one hash.
#[inline]
pub fn normal_f32(h: u64) -> f32 {
    let s = (h & 0xFFFF) + ((h >> 16) & 0xFFFF) + ((h >> 32) & 0xFFFF) + (h >> 48);
    // Mean 2 * 65535, variance 4 / 12 * 65536^2.
    (s as f32 - 131_070.0) * (1.0 / 37_837.2)
}

/// Named random streams, so adding a stream never shifts another.
pub mod stream {
    pub const EPISODE: u64 = 1;
    pub const OCCLUDER: u64 = 2;
    pub const PIXEL_NOISE: u64 = 3;
    pub const DEPTH_NOISE: u64 = 4;
    pub const DEPTH_HOLES: u64 = 5;
    pub const DROP: u64 = 6;
    pub const JITTER: u64 = 7;
    pub const ROBOT: u64 = 8;
    pub const CAMERA: u64 = 9;
}

/// A sequential generator for scripting (SplitMix64), seeded from a key tuple.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(keys: &[u64]) -> Self {
        Rng { state: hash(keys) }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.state)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform in [lo, hi) as f32.
    pub fn rangef(&mut self, lo: f32, hi: f32) -> f32 {
        self.range(f64::from(lo), f64::from(hi)) as f32
    }

    /// Uniform integer in [0, n) (n >= 1).
    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n.max(1)
    }

    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hashes_are_pinned() {
        // Pinned values: a change here changes every frame of every dataset.
        assert_eq!(mix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(hash(&[1, 2, 3]), hash(&[1, 2, 3]));
        assert_ne!(hash(&[1, 2, 3]), hash(&[3, 2, 1]));
    }

    #[test]
    fn distributions_are_sane() {
        let n = 20_000u64;
        let (mut s, mut s2, mut u) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..n {
            let x = f64::from(normal_f32(hash(&[i])));
            s += x;
            s2 += x * x;
            u += f64::from(unit_f32(hash(&[i, 1])));
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((var - 1.0).abs() < 0.05, "{var}");
        assert!((u / n as f64 - 0.5).abs() < 0.01);
    }
}
