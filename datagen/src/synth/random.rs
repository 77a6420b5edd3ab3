//! The samplers every part of the simulator draws with, from one ChaCha stream: uniform, Bernoulli and
//! standard normal. One home, so the scene, the sensor tilt and the LiDAR noise draw the same way.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Uniform in `[a, b)`.
pub fn uniform(rng: &mut ChaCha8Rng, a: f64, b: f64) -> f64 {
    a + (b - a) * rng.random::<f64>()
}

/// True with probability `p`.
pub fn chance(rng: &mut ChaCha8Rng, p: f64) -> bool {
    rng.random::<f64>() < p
}

/// Standard normal draw (Box-Muller; `rand_distr` is not worth a dependency for this).
pub fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}
