//! The corruption of measured grain stresses shared by the outlier tests (`tests/outliers.rs`) and
//! the detection-rate bench (`benches/outliers.rs`): magnitudes in units of the noise std, grains
//! drawn from a seeded stream, so that both see the same corrupted grains for the same seed.

use grainforce::fabric::{Dim, GrainStresses};
use grainforce::tensor::{Mat3, Stress, Vec3, VOIGT, VOIGT_2D};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// How a grain's measurement is corrupted (the list), with a magnitude in units of the
/// noise std `s`.
#[derive(Debug, Clone, Copy)]
pub enum Mode {
    /// `±k s` on every independent component.
    Additive,
    /// σ multiplied by `1 + k s √d / ‖σ‖` (a change of Frobenius-like size k s √d).
    Scale,
    /// σ rotated about a random axis by the angle that changes it by about k s √d.
    Rotate,
    /// Stresses of pairs of grains exchanged (magnitude ignored).
    Swap,
}

/// Corrupts `count` random grains with a non-zero true stress (`truth`: not the rattlers); returns
/// them, sorted.
pub fn corrupt(st: &mut GrainStresses, truth: &[Stress], dim: Dim, mode: Mode, k: f64, s: f64, count: usize, seed: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let comps: &[(usize, usize)] = if dim == Dim::Two { &VOIGT_2D } else { &VOIGT };
    let d = comps.len() as f64;
    let mut pool: Vec<usize> = (0..st.stress.len()).filter(|&g| st.stress[g].is_some() && truth[g].norm() > 0.0).collect();
    for i in 0..count {
        let j = rng.random_range(i..pool.len());
        pool.swap(i, j);
    }
    let mut chosen = pool[..count].to_vec();
    match mode {
        Mode::Additive => {
            for &g in &chosen {
                let m = &mut st.stress[g].as_mut().unwrap().0;
                for &(i, j) in comps {
                    let e = if rng.random::<bool>() { k * s } else { -k * s };
                    m[(i, j)] += e;
                    if i != j {
                        m[(j, i)] += e;
                    }
                }
            }
        }
        Mode::Scale => {
            for &g in &chosen {
                let m = &mut st.stress[g].as_mut().unwrap().0;
                let f = 1.0 + k * s * d.sqrt() / m.norm();
                *m *= f;
            }
        }
        Mode::Rotate => {
            for &g in &chosen {
                let m = &mut st.stress[g].as_mut().unwrap().0;
                let axis = if dim == Dim::Two { Vec3::z() } else { Vec3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) };
                // A rotation by θ changes a deviatoric tensor by ~2θ‖dev σ‖ at most: aim for k s √d.
                let dev = (*m - Mat3::identity() * (m.trace() / 3.0)).norm().max(1e-30);
                let angle = (k * s * d.sqrt() / dev).min(std::f64::consts::FRAC_PI_2);
                let r: Mat3 = *nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle).matrix();
                *m = r * *m * r.transpose();
            }
        }
        Mode::Swap => {
            if chosen.len() % 2 == 1 {
                chosen.pop();
            }
            for pair in chosen.chunks(2) {
                st.stress.swap(pair[0], pair[1]);
            }
        }
    }
    chosen.sort_unstable();
    chosen
}
