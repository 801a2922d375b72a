//! Visibility maps: how much of a ground-truth box shows the object.
//!
//! [`mbd`] is the official minimum-barrier-distance solver (bit-exact);
//! [`boxmap`] turns image + boxes into image-size maps the way the official
//! training pipeline does (or takes ground-truth visible masks instead).
//! The maps feed the positive sampler in [`crate::assign`].

pub mod boxmap;
pub mod mbd;

pub use mbd::{MbdConfig, MbdMode, MbdWorkspace};

/// A small deterministic PRNG (SplitMix64): reproducible fill colours and
/// positive draws from a seed, with no dependency. Not cryptographic.
///
/// ```
/// use candle_radet::visibility::Rng;
/// let (mut a, mut b) = (Rng::new(7), Rng::new(7));
/// assert_eq!(a.next_u64(), b.next_u64());
/// let u = a.next_f64();
/// assert!((0.0..1.0).contains(&u));
/// ```
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 24 random bits.
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in `0..=255` (a fill colour channel).
    pub fn next_u8(&mut self) -> u8 {
        (self.next_u64() >> 56) as u8
    }
}
