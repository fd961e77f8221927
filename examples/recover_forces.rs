//! The library in a few lines: generate a packing whose forces are known, measure its grain
//! stresses with 0.1 % noise, solve the GEM system three ways, and compare with the truth.
//!
//! Run: `cargo run --release --example recover_forces`

use grainforce::assemble::{assemble, AssembleParams};
use grainforce::diagnostics::macro_stress_reconstructed;
use grainforce::solve::{solve, Method, SolveParams};
use grainforce::synth::{generate, Noise, NoiseStd, SynthParams};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let truth = generate(&SynthParams { n_grains: 300, noise: Some(Noise { std: NoiseStd::Relative(1e-3) }), ..SynthParams::default() })?;
    let system = assemble(&truth.fabric, &truth.stresses, &AssembleParams::default());
    println!("{} grains, {} contacts: {} unknowns, {} equations", system.counts.grains, system.counts.contacts, system.counts.unknowns, system.counts.equations);
    for method in [Method::LeastSquares, Method::Equilibrium, Method::Conic { friction: Some(0.5) }] {
        let sol = solve(&system, &truth.fabric, &SolveParams { method, ..SolveParams::default() })?;
        let err: f64 = sol.forces.iter().zip(&truth.true_forces).map(|(a, b)| (a - b).norm_squared()).sum::<f64>().sqrt()
            / truth.true_forces.iter().map(|b| b.norm_squared()).sum::<f64>().sqrt();
        let s = macro_stress_reconstructed(&truth.fabric, &sol.forces, truth.volume);
        println!("{method:>20}: rms force error {err:.3e}, ⟨σ⟩yy = {:.1} kPa (applied −160.0)", s[(1, 1)] / 1e3);
    }
    Ok(())
}
