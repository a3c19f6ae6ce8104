//! [`NoiseSource`]: the seeded standard-normal generator of an iterative action expert's
//! initial noise, with an explicit override (a caller's own noise for the next sample).
//!
//! The generator is π0.5's (adapters/pi05/src/model.rs, `Pi05Expert::draw_noise`), bit for
//! bit: a splitmix64 state, and per value two draws turned into one standard normal by
//! Box–Muller in f64, rounded to f32:
//!
//! ```text
//! u1 = max((splitmix64 >> 11) / 2^53, 1e-300)
//! u2 = (splitmix64 >> 11) / 2^53
//! value = f32(sqrt(−2 ln u1) · cos(2π u2))
//! ```
//!
//! (the sine half of the pair is not used). Seeding sets the state to `seed ^ stream`; the
//! stream constant keeps experts seeded with the same episode seed apart (π0.5's is
//! `0x5049_3035`).

use ecovla_core::ModelError;

/// One step of splitmix64: advances `state` by the golden-ratio increment
/// `0x9E37_79B9_7F4A_7C15` and returns the state mixed by two xor-shift-multiplies and a
/// final xor-shift.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A splitmix64 generator and the two distributions ecovla draws from it: the seeded
/// random weights of the built-in demos and the initial noise of [`NoiseSource`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// The next 64 random bits ([`splitmix64`]).
    pub fn next_u64(&mut self) -> u64 {
        splitmix64(&mut self.0)
    }

    /// A uniform f64 in `[0, 1)` from the top 53 bits of one draw.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A standard normal f64 by Box–Muller from two draws (the cosine half):
    /// `sqrt(−2 ln max(u1, 1e-300)) · cos(2π u2)`.
    pub fn standard_normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// The seeded initial-noise generator of an expert, and the override that replaces its
/// next draw (see the module docs for the generator).
#[derive(Clone, Debug)]
pub struct NoiseSource {
    stream: u64,
    rng: SplitMix64,
    next: Option<Vec<f32>>,
}

impl NoiseSource {
    /// A generator in state `seed ^ stream`, without an override.
    pub fn new(seed: u64, stream: u64) -> Self {
        Self {
            stream,
            rng: SplitMix64(seed ^ stream),
            next: None,
        }
    }

    /// Restarts the generator at state `seed ^ stream` (an episode's reset) and drops any
    /// pending override.
    pub fn reseed(&mut self, seed: u64) {
        self.rng = SplitMix64(seed ^ self.stream);
        self.next = None;
    }

    /// `n` standard normal values from the generator.
    pub fn draw(&mut self, n: usize) -> Vec<f32> {
        let mut out = vec![0.0; n];
        self.draw_into(&mut out);
        out
    }

    /// Fills `out` with standard normal values from the generator (as [`NoiseSource::draw`]).
    pub fn draw_into(&mut self, out: &mut [f32]) {
        for v in out {
            *v = self.rng.standard_normal() as f32;
        }
    }

    /// Uses `noise`, `rows × cols` values, as the next sample's initial noise instead of
    /// drawing it; an error naming the expected count and shape when it has another length.
    pub fn set_override(
        &mut self,
        noise: Vec<f32>,
        rows: usize,
        cols: usize,
    ) -> Result<(), ModelError> {
        check_len(noise.len(), rows, cols)?;
        self.next = Some(noise);
        Ok(())
    }

    /// Whether the next [`NoiseSource::next`] returns an override.
    pub fn has_override(&self) -> bool {
        self.next.is_some()
    }

    /// The initial noise of the next sample, `rows × cols` values: the override when one
    /// is set (consumed; the generator does not advance), else a draw. An override of
    /// another length (set for another shape) is dropped and reported.
    pub fn next(&mut self, rows: usize, cols: usize) -> Result<Vec<f32>, ModelError> {
        match self.next.take() {
            Some(noise) => {
                check_len(noise.len(), rows, cols)?;
                Ok(noise)
            }
            None => Ok(self.draw(rows * cols)),
        }
    }
}

fn check_len(found: usize, rows: usize, cols: usize) -> Result<(), ModelError> {
    if found == rows * cols {
        return Ok(());
    }
    Err(ModelError::Input {
        what: "initial noise".into(),
        expected: format!("{} values ({rows} × {cols})", rows * cols),
        found: found.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// π0.5's stream constant (adapters/pi05/src/model.rs, `Pi05Expert::reset`).
    const PI05_STREAM: u64 = 0x5049_3035;

    /// The first 8 values π0.5's `draw_noise` gives after `reset(7)`, from a transcription
    /// of that code (Python integers masked to 64 bits, `math.log`/`math.cos`), as f32 bits.
    const PI05_SEED7: [u32; 8] = [
        0x3ec9_2479,
        0xbfd7_c857,
        0x3f48_b139,
        0xbfd6_19e8,
        0xbec7_3154,
        0x3eb8_c3a6,
        0xbfc9_58b0,
        0x401a_a6cf,
    ];

    fn pi05_seed7() -> Vec<f32> {
        PI05_SEED7.iter().map(|&b| f32::from_bits(b)).collect()
    }

    #[test]
    fn splitmix64_matches_the_reference_sequence() {
        // From state 0, the values every splitmix64 implementation gives (checked against a
        // Python transcription with integers masked to 64 bits).
        let mut s = 0u64;
        let got: Vec<u64> = (0..3).map(|_| splitmix64(&mut s)).collect();
        assert_eq!(
            got,
            [
                0xE220_A839_7B1D_CDAF,
                0x6E78_9E6A_A1B9_65F4,
                0x06C4_5D18_8009_454F
            ]
        );
    }

    #[test]
    fn draws_reproduce_the_pi05_generator() {
        let mut noise = NoiseSource::new(7, PI05_STREAM);
        assert_eq!(noise.draw(8), pi05_seed7());
        // The stream continues; a reseed starts it over.
        let more = noise.draw(4);
        assert_ne!(more, pi05_seed7()[..4]);
        noise.reseed(7);
        let again = noise.draw(12);
        assert_eq!(again[..8], pi05_seed7());
        assert_eq!(again[8..], more);
        // Another seed, another sequence.
        assert_ne!(NoiseSource::new(8, PI05_STREAM).draw(8), pi05_seed7());
    }

    #[test]
    fn next_returns_the_override_once_then_draws() {
        let mut noise = NoiseSource::new(7, PI05_STREAM);
        let own = vec![0.5, -0.25, 1.0, 2.0, -1.0, 0.0];
        noise.set_override(own.clone(), 2, 3).unwrap();
        assert!(noise.has_override());
        assert_eq!(noise.next(2, 3).unwrap(), own);
        assert!(!noise.has_override());
        // The override did not advance the generator.
        assert_eq!(noise.next(2, 4).unwrap(), pi05_seed7());
    }

    #[test]
    fn reseed_drops_the_override() {
        let mut noise = NoiseSource::new(1, PI05_STREAM);
        noise.set_override(vec![9.0; 8], 2, 4).unwrap();
        noise.reseed(7);
        assert_eq!(noise.next(2, 4).unwrap(), pi05_seed7());
    }

    #[test]
    fn overrides_of_the_wrong_length_name_the_expected_count() {
        let mut noise = NoiseSource::new(7, PI05_STREAM);
        let err = noise.set_override(vec![0.0; 5], 2, 3).unwrap_err();
        assert_eq!(
            err.to_string(),
            "invalid input `initial noise`: expected 6 values (2 × 3), found 5"
        );
        assert!(!noise.has_override());

        noise.set_override(vec![0.0; 6], 2, 3).unwrap();
        let err = noise.next(4, 2).unwrap_err();
        assert!(
            matches!(&err, ModelError::Input { what, expected, found }
                if what == "initial noise" && expected == "8 values (4 × 2)" && found == "6"),
            "{err}"
        );
        // The mismatched override is gone: the next call draws.
        assert_eq!(noise.next(2, 4).unwrap(), pi05_seed7());
    }
}
