//! Measurement noise and corrupted grains, applied to the true grain stresses.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, UnitSphere};

use super::{param, SynthError, SynthParams, Synthetic};
use crate::tensor::{Mat3, Stress, Vec3, VOIGT, VOIGT_2D};

/// ChaCha streams of the noise and of the corruption (the packing uses its own).
const STREAM_NOISE: u64 = 2;
const STREAM_CORRUPT: u64 = 3;

/// Gaussian noise on every independent stress component (3D: the six Voigt components; 2D:
/// `xx yy xy`), independent between components and grains; its standard deviation is recorded in
/// [`crate::fabric::GrainStresses::std`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Noise {
    /// The standard deviation.
    pub std: NoiseStd,
}

/// The standard deviation of [`Noise`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NoiseStd {
    /// In Pa.
    Absolute(f64),
    /// As a fraction of the mean Frobenius norm of the (non-zero) true grain stresses.
    Relative(f64),
}

/// A set of corrupted grains: the outliers a robust solver must find.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corruption {
    /// How many grains.
    pub grains: CorruptCount,
    /// What is done to them.
    pub mode: CorruptionMode,
}

/// How many grains are corrupted (chosen at random among those with a non-zero stress).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CorruptCount {
    /// Exactly this many.
    Count(usize),
    /// This fraction of all grains, rounded to the nearest integer.
    Fraction(f64),
}

/// What a corruption does to a grain's measured stress σ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CorruptionMode {
    /// `±error` (Pa, sign drawn per component) added to every independent component.
    Additive {
        /// Magnitude, Pa.
        error: f64,
    },
    /// `σ ← factor · σ` (a strain multiplied, through a linear constitutive law).
    Scale {
        /// The factor.
        factor: f64,
    },
    /// `σ ← R σ Rᵀ`, R a rotation by `angle` (rad) about a random axis (2D: about z).
    Rotate {
        /// The angle, rad.
        angle: f64,
    },
    /// The tensors of pairs of grains are exchanged (an odd count is made even by one more grain).
    Swap,
}

/// Applies [`SynthParams::noise`] then [`SynthParams::corrupt`] to `syn.stresses`.
pub(crate) fn apply(p: &SynthParams, syn: &mut Synthetic, nd: usize) -> Result<(), SynthError> {
    let n = syn.true_stress.len();
    let comps: &[(usize, usize)] = if nd == 2 { &VOIGT_2D } else { &VOIGT };
    let mut stress: Vec<Stress> = syn.true_stress.clone();
    let mut std = vec![None; n];
    if let Some(noise) = p.noise {
        let s = match noise.std {
            NoiseStd::Absolute(s) => s,
            NoiseStd::Relative(f) => {
                let norms: Vec<f64> = syn.true_stress.iter().map(Stress::norm).filter(|v| *v > 0.0).collect();
                f * norms.iter().sum::<f64>() / norms.len().max(1) as f64
            }
        };
        if !(s.is_finite() && s >= 0.0) {
            return Err(param("noise", format!("standard deviation {s} Pa must be ≥ 0")));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
        rng.set_stream(STREAM_NOISE);
        let normal = Normal::new(0.0, s).map_err(|e| param("noise", e.to_string()))?;
        for (st, sd) in stress.iter_mut().zip(std.iter_mut()) {
            for &(i, j) in comps {
                let e = normal.sample(&mut rng);
                st.0[(i, j)] += e;
                if i != j {
                    st.0[(j, i)] += e;
                }
            }
            *sd = Some(s);
        }
    }
    let mut corrupted = Vec::new();
    if let Some(c) = p.corrupt {
        let eligible: Vec<usize> = (0..n).filter(|&g| syn.true_stress[g].norm() > 0.0).collect();
        let mut k = match c.grains {
            CorruptCount::Count(k) => k,
            CorruptCount::Fraction(f) => {
                if !(0.0..=1.0).contains(&f) {
                    return Err(param("corrupt", format!("fraction {f} must be in [0, 1]")));
                }
                (f * n as f64).round() as usize
            }
        };
        if c.mode == CorruptionMode::Swap && k % 2 == 1 {
            k += 1;
        }
        if k > eligible.len() {
            return Err(param("corrupt", format!("{k} corrupted grains asked for, but only {} grains carry a stress", eligible.len())));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
        rng.set_stream(STREAM_CORRUPT);
        // Partial Fisher–Yates: the first k of a random permutation.
        let mut pool = eligible;
        for i in 0..k {
            let j = rng.random_range(i..pool.len());
            pool.swap(i, j);
        }
        let chosen: Vec<usize> = pool[..k].to_vec();
        match c.mode {
            CorruptionMode::Additive { error } => {
                for &g in &chosen {
                    for &(i, j) in comps {
                        let e = if rng.random::<bool>() { error } else { -error };
                        stress[g].0[(i, j)] += e;
                        if i != j {
                            stress[g].0[(j, i)] += e;
                        }
                    }
                }
            }
            CorruptionMode::Scale { factor } => {
                for &g in &chosen {
                    stress[g].0 *= factor;
                }
            }
            CorruptionMode::Rotate { angle } => {
                for &g in &chosen {
                    let axis = if nd == 2 {
                        Vec3::z()
                    } else {
                        let v: [f64; 3] = UnitSphere.sample(&mut rng);
                        Vec3::new(v[0], v[1], v[2])
                    };
                    let r: Mat3 = *nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle).matrix();
                    stress[g].0 = r * stress[g].0 * r.transpose();
                }
            }
            CorruptionMode::Swap => {
                for pair in chosen.chunks(2) {
                    stress.swap(pair[0], pair[1]);
                }
            }
        }
        corrupted = chosen;
        corrupted.sort_unstable();
    }
    syn.stresses.stress = stress.into_iter().map(Some).collect();
    syn.stresses.std = std;
    syn.corrupted = corrupted;
    Ok(())
}

/// New noisy (and corrupted) stresses for an already generated `syn`, drawn from `noise_seed`
/// instead of the packing's seed: the same fabric and true forces with a fresh measurement, for
/// Monte-Carlo studies. `p` supplies the noise and corruption settings.
pub fn perturb_stresses(syn: &Synthetic, p: &SynthParams, noise_seed: u64) -> Result<crate::fabric::GrainStresses, SynthError> {
    let mut s = syn.clone();
    let q = SynthParams { seed: noise_seed, ..p.clone() };
    apply(&q, &mut s, syn.fabric.dim.n())?;
    Ok(s.stresses)
}
