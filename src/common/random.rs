//! Seeded random draws shared by weight initialisation and the latent noise of stochastic
//! models.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// A standard normal draw from `rng`: Box-Muller on two uniform draws (the cosine branch).
/// Shared by weight initialisation and the latent noise of stochastic models.
pub fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]: ln is finite
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
