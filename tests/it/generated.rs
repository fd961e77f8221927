//! Exact ground truth: generated packings with statically admissible force networks
//! (`grainforce::synth`). Noise-free data are recovered to round-off by every estimator; with noise
//! the error grows linearly with the noise level, and enforcing equilibrium does not hurt.

use crate::common::*;
use grainforce::assemble::{assemble, AssembleParams};
use grainforce::fabric::Dim;
use grainforce::solve::{solve, Backend, Method, SolveParams, Weighting};
use grainforce::synth::{generate, Noise, NoiseStd, SynthParams};

fn params(dim: Dim, n: usize, friction: f64, seed: u64) -> SynthParams {
    SynthParams { dim, n_grains: n, friction, seed, ..SynthParams::default() }
}

#[test]
fn noise_free_networks_are_recovered_by_every_estimator() {
    let cases = [
        (Dim::Two, 10, 0.0),
        (Dim::Two, 200, 0.5),
        (Dim::Three, 10, 0.5),
        (Dim::Three, 300, 0.0),
        (Dim::Three, 1000, 0.5),
        (Dim::Two, 5000, 0.3),
        (Dim::Three, 5000, 0.5),
    ];
    for (dim, n, mu) in cases {
        let syn = generate(&params(dim, n, mu, 7)).unwrap();
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let mut methods = vec![(Method::LeastSquares, Backend::Normal), (Method::Equilibrium, Backend::Normal)];
        if n <= 1000 {
            methods.push((Method::LeastSquares, Backend::Qr));
            methods.push((Method::Conic { friction: Some(mu) }, Backend::Normal));
        }
        if n <= 300 {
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
        p.seed = 11; // same fabric and truth...
        let noisy = grainforce::synth::perturb_stresses(syn, &p, 1000 + r).unwrap(); // ...new noise
        let sys = assemble(&syn.fabric, &noisy, &AssembleParams::default());
        let sol = solve(&sys, &syn.fabric, &SolveParams { method, weighting: Weighting::Unit, ..Default::default() }).unwrap();
        acc += rms_rel_error(&sol.forces, &syn.true_forces);
    }
    acc / reps as f64
}

#[test]
fn force_error_grows_linearly_with_noise() {
    let syn = generate(&params(Dim::Three, 400, 0.5, 11)).unwrap();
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
    let syn = generate(&params(Dim::Three, 300, 0.5, 13)).unwrap();
    let reps = 40;
    let lsq = error_at(&syn, 1e-2, reps, Method::LeastSquares);
    let eq = error_at(&syn, 1e-2, reps, Method::Equilibrium);
    eprintln!("mean rms force error over {reps} noise draws: lsq {lsq:.4e}, equilibrium {eq:.4e}");
    assert!(eq <= lsq, "equilibrium {eq} > lsq {lsq}");
}
