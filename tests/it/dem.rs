//! Independent ground truth: quasi-static frictional packings computed by the DEM code YADE
//! (`../shared/fixtures/dem/`). GEM recovers YADE's contact forces from its grain stresses,
//! contact points and the wall (load-cell) totals.
//!
//! Why the error is what it is: YADE's states are in equilibrium to ~1e-9 (relative force and
//! moment residuals, see the fixture's `equilibrium` block) and its grain stresses are exactly
//! Eq. 5 of its own forces and contact points (not symmetrised; GEM uses the symmetric part, the
//! antisymmetric part being the moment, ~1e-9). The data are therefore consistent to ~1e-9 and GEM
//! recovers the forces to that level, far below any measurement noise.

use crate::common::*;
use grainforce::assemble::{assemble, AssembleParams};
use grainforce::diagnostics;
use grainforce::solve::{solve, Method, SolveParams};

fn check(name: &str) {
    let s = load_dem(name);
    let sys = assemble(&s.fabric, &s.stresses, &AssembleParams::default());
    for method in [Method::LeastSquares, Method::Equilibrium, Method::Conic { friction: Some(s.friction) }] {
        let sol = solve(&sys, &s.fabric, &SolveParams { method, ..Default::default() }).unwrap();
        let max = max_rel_error(&sol.forces, &s.truth);
        let rms = rms_rel_error(&sol.forces, &s.truth);
        let rank = sol.rank.as_ref().unwrap();
        eprintln!(
            "{name} {method}: {} grains, {} contacts, {} unknowns, {} equations, cond ≈ {:.1e}; force error max {max:.2e}, rms {rms:.2e} (relative to the largest / rms force)",
            sys.counts.grains, sys.counts.contacts, sys.counts.unknowns, sys.counts.equations, rank.condition
        );
        eprintln!("  status {:?}, iterations {}", sol.conic_status, sol.iterations);
        let tol = if matches!(method, Method::Conic { .. }) { 1e-7 } else { 1e-8 };
        assert!(max < tol, "{name} {method}: max error {max}");
        // ⟨σ⟩ from the recovered forces equals YADE's boundary stress.
        let rec = diagnostics::macro_stress_reconstructed(&s.fabric, &sol.forces, s.volume);
        let d = (rec - s.boundary_stress).norm() / s.boundary_stress.norm();
        assert!(d < 1e-6, "{name} {method}: ⟨σ⟩ differs by {d}");
    }
    // Eq. 11 on the input stresses reproduces YADE's particle average stress.
    let (meas, cover) = diagnostics::macro_stress_measured(&s.fabric, &s.stresses, s.volume);
    assert_eq!(cover, 1.0);
    let sym = grainforce::tensor::sym(&s.particle_average_stress);
    assert!((meas - sym).norm() / sym.norm() < 1e-9);
}

#[test]
fn yade_isotropic_state_is_recovered() {
    check("triaxial3d-300-step00.json");
}

#[test]
fn yade_deviatoric_state_is_recovered() {
    check("triaxial3d-300-step01.json");
}

#[test]
fn macro_stress_identities_hold_on_yade_forces() {
    // Eq. 12 (grain form), its boundary form and Eq. 13 agree on a network in equilibrium.
    let s = load_dem("triaxial3d-300-step01.json");
    let a = diagnostics::macro_stress_reconstructed(&s.fabric, &s.truth, s.volume);
    let b = diagnostics::macro_stress_boundary(&s.fabric, &s.truth, s.volume);
    let c = diagnostics::macro_stress_christoffersen(&s.fabric, &s.truth, s.volume);
    let n = a.norm();
    assert!((a - b).norm() / n < 1e-8, "{a} {b}");
    assert!((a - c).norm() / n < 1e-8, "{a} {c}");
    assert!((b - s.boundary_stress).norm() / n < 1e-9);
}

#[test]
fn iterative_backend_recovers_yade_forces() {
    // The iterative backend (matrix-free CGLS in its locality order, local rank check) on YADE's
    // independent data: the same forces as the direct path, and YADE's to its consistency level.
    use grainforce::solve::iterative::{IterativeParams, IterativeSystem, Operator};
    use grainforce::solve::{row_weights, Backend, Weighting};
    for name in ["triaxial3d-300-step00.json", "triaxial3d-300-step01.json"] {
        let s = load_dem(name);
        let sys = assemble(&s.fabric, &s.stresses, &AssembleParams::default());
        let w = row_weights(&sys, Weighting::Unit);
        let it = IterativeSystem::new(&sys, &w, &IterativeParams::default());
        assert!(matches!(it.op, Operator::MatrixFree(_)), "{name}: the YADE packing is matrix-free");
        let iter = solve(&sys, &s.fabric, &SolveParams { backend: Backend::Iterative, ..Default::default() }).unwrap();
        let direct = solve(&sys, &s.fabric, &SolveParams { backend: Backend::Qr, ..Default::default() }).unwrap();
        let d = max_rel_error(&iter.forces, &direct.forces);
        let max = max_rel_error(&iter.forces, &s.truth);
        eprintln!("{name}: iterative ({} it.) vs QR {d:.1e}, vs YADE {max:.1e}", iter.iterations);
        assert!(d < 1e-9, "{name}: iterative vs QR {d:e}");
        assert!(max < 1e-8, "{name}: iterative vs YADE {max:e}");
        assert_eq!(iter.rank.as_ref().map(|r| r.local), Some(true));
    }
}

/// Flagging on noise-free data: the robust noise scale is floored at `NOISE_FLOOR` of the
/// weighted stresses, so YADE's round-off (κ̂ ≈ 2e-11 without the floor, which flagged 41 of 300
/// grains) flags nothing, while a grain whose stress is 1 % off is still found.
#[test]
fn flagging_yade_data_finds_the_one_bad_grain_and_no_round_off() {
    use grainforce::diagnostics::fit::{fit_and_flag, FlagOptions};
    let s = load_dem("triaxial3d-300-step00.json");
    let params = SolveParams::default();
    let opts = FlagOptions { force_std: false, ..Default::default() };
    let clean = fit_and_flag(&s.fabric, &s.stresses, &params, &opts).unwrap();
    assert!(clean.flagged().is_empty(), "flagged on noise-free data: {:?} (κ̂ = {:e})", clean.flagged(), clean.noise_scale_estimate);
    let bad = (0..s.fabric.grains.len()).find(|&g| s.stresses.stress[g].is_some() && s.fabric.contacts.iter().filter(|c| c.a == g || matches!(c.b, grainforce::fabric::Partner::Grain(b) if b == g)).count() >= 6).unwrap();
    let mut st = s.stresses.clone();
    st.stress[bad] = st.stress[bad].map(|x| grainforce::tensor::Stress(x.0 * 1.01));
    let out = fit_and_flag(&s.fabric, &st, &params, &opts).unwrap();
    assert_eq!(out.flagged(), vec![bad], "κ̂ = {:e}", out.noise_scale_estimate);
}
