//! Exact ground truth: generated packings with statically admissible force networks
//! (`grainforce::synth`). Noise-free data are recovered to round-off by every estimator; with noise
//! the error grows linearly with the noise level, and enforcing equilibrium does not hurt.

use crate::common::*;
use grainforce::assemble::{assemble, AssembleParams};
use grainforce::fabric::Dim;
use grainforce::solve::{solve, Backend, Method, SolveParams, Weighting};
use grainforce::synth::{generate, Admissibility, Noise, NoiseStd, SynthParams};

fn params(dim: Dim, n: usize, friction: f64, seed: u64) -> SynthParams {
    SynthParams { dim, n_grains: n, friction, seed, ..SynthParams::default() }
}

/// Large packings: equilibrium-only networks (exact balance, not all compressive) and a shorter
/// relaxation, so that the test stays fast; the least-squares estimators do not need admissibility.
fn large(dim: Dim, n: usize, seed: u64) -> SynthParams {
    SynthParams { admissibility: Admissibility::EquilibriumOnly, relax_iterations: 1500, ..params(dim, n, 0.5, seed) }
}

#[test]
fn noise_free_networks_are_recovered_by_every_estimator() {
    // Admissible networks (compressive, inside the cone): every estimator, the conic one included.
    // Equilibrium-only networks of 2,500 grains: the least-squares estimators.
    let cases = [
        (Dim::Two, 10, 0.0, true),
        (Dim::Two, 150, 0.5, true),
        (Dim::Three, 10, 0.5, true),
        (Dim::Three, 150, 0.0, true),
        (Dim::Three, 300, 0.5, true),
        (Dim::Two, 2500, 0.5, false),
        (Dim::Three, 2500, 0.5, false),
    ];
    for (dim, n, mu, exact) in cases {
        let p = if exact { params(dim, n, mu, 7) } else { large(dim, n, 7) };
        let syn = generate(&p).unwrap();
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let mut methods = vec![(Method::LeastSquares, Backend::Normal), (Method::Equilibrium, Backend::Normal)];
        if exact {
            methods.push((Method::LeastSquares, Backend::Qr));
            methods.push((Method::Conic { friction: Some(mu) }, Backend::Normal));
        }
        if n <= 150 {
            // nalgebra's dense SVD is cubic: the cross-check stays on small systems.
            methods.push((Method::LeastSquares, Backend::DenseSvd));
        }
        for (method, backend) in methods {
            let sol = solve(&sys, &syn.fabric, &SolveParams { method, backend, ..Default::default() })
                .unwrap_or_else(|e| panic!("{dim:?} n={n} μ={mu} {method} {backend:?}: {e}"));
            let err = max_rel_error(&sol.forces, &syn.true_forces);
            eprintln!("{dim:?} {n:>5} grains μ={mu}: {method} {backend:?}: max force error {err:.2e}");
            let tol = if matches!(method, Method::Conic { .. }) { 1e-7 } else { 1e-8 };
            assert!(err < tol, "{dim:?} n={n} μ={mu} {method} {backend:?}: error {err}");
        }
    }
}

/// Relative RMS force error for stress noise of relative std `s`, averaged over `reps` seeds.
fn error_at(syn: &grainforce::synth::Synthetic, s: f64, reps: u64, method: Method) -> f64 {
    let mut acc = 0.0;
    for r in 0..reps {
        let mut p = params(syn.fabric.dim, syn.fabric.grains.len(), 0.5, 11);
        p.noise = Some(Noise { std: NoiseStd::Relative(s) });
        // The same fabric and true forces, a new noise draw.
        let noisy = grainforce::synth::perturb_stresses(syn, &p, 1000 + r).unwrap();
        let sys = assemble(&syn.fabric, &noisy, &AssembleParams::default());
        let sol = solve(&sys, &syn.fabric, &SolveParams { method, weighting: Weighting::Unit, ..Default::default() }).unwrap();
        acc += rms_rel_error(&sol.forces, &syn.true_forces);
    }
    acc / reps as f64
}

#[test]
fn force_error_grows_linearly_with_noise() {
    let syn = generate(&large(Dim::Three, 400, 11)).unwrap();
    let levels = [1e-4, 3e-4, 1e-3, 3e-3, 1e-2];
    let errs: Vec<f64> = levels.iter().map(|&s| error_at(&syn, s, 4, Method::LeastSquares)).collect();
    // Least-squares fit of log(err) = a + b log(s): slope 1 for a linear estimator.
    let (xs, ys): (Vec<f64>, Vec<f64>) = levels.iter().zip(&errs).map(|(s, e)| (s.ln(), e.ln())).unzip();
    let n = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
    let slope = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum::<f64>() / xs.iter().map(|x| (x - mx).powi(2)).sum::<f64>();
    eprintln!("noise levels {levels:?} → rms force errors {errs:?}; log-log slope {slope:.4}");
    assert!((slope - 1.0).abs() < 0.05, "slope {slope}");
    // And the error per unit noise is of order one (the system is well conditioned).
    let gain = errs[2] / levels[2];
    assert!(gain > 0.05 && gain < 50.0, "gain {gain}");
}

#[test]
fn exact_equilibrium_is_no_worse_than_least_squares_over_monte_carlo() {
    let syn = generate(&large(Dim::Three, 300, 13)).unwrap();
    let reps = 40;
    let lsq = error_at(&syn, 1e-2, reps, Method::LeastSquares);
    let eq = error_at(&syn, 1e-2, reps, Method::Equilibrium);
    eprintln!("mean rms force error over {reps} noise draws: lsq {lsq:.4e}, equilibrium {eq:.4e}");
    assert!(eq <= lsq, "equilibrium {eq} > lsq {lsq}");
}
