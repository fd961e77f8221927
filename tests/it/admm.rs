//! The ADMM conic solver against the interior-point reference (clarabel) and against exact
//! admissible networks: same answer, every constraint kept.

use crate::common::*;
use grainforce::assemble::{assemble, AssembleParams, System};
use grainforce::fabric::{Dim, Fabric};
use grainforce::solve::admm::{self, AdmmOutput, AdmmParams};
use grainforce::solve::consensus;
use grainforce::solve::{row_weights, solve, ConicSolver, Method, Solution, SolveParams, Weighting};
use grainforce::synth::{generate, perturb_stresses, Noise, NoiseStd, SynthParams};
use grainforce::tensor::Vec3;

fn conic(sys: &System, fabric: &Fabric, mu: Option<f64>, solver: ConicSolver) -> Solution {
    let p = SolveParams { method: Method::Conic { friction: mu }, conic_solver: solver, ..Default::default() };
    solve(sys, fabric, &p).unwrap_or_else(|e| panic!("{solver:?} μ={mu:?}: {e}"))
}

fn rel_diff(a: &[Vec3], b: &[Vec3]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y).norm_squared()).sum();
    let den: f64 = b.iter().map(|y| y.norm_squared()).sum();
    (num / den).sqrt()
}

/// Largest violation of `|f_t| ≤ μ f_n` (and `f_n ≥ 0`) over the contacts, relative to the largest
/// force.
fn cone_violation(fabric: &Fabric, forces: &[Vec3], mu: Option<f64>) -> f64 {
    let fmax = forces.iter().map(|f| f.norm()).fold(0.0, f64::max);
    let mut worst = 0.0f64;
    for (c, f) in fabric.contacts.iter().zip(forces) {
        let Some(n) = fabric.normal(c) else { continue };
        let fnorm = -f.dot(&n);
        let ft = (f + n * fnorm).norm();
        let v = match mu {
            Some(mu) => ft - mu * fnorm,
            None => -fnorm,
        };
        worst = worst.max(v);
    }
    worst / fmax
}

/// Largest |K_e x − b_e| (scaled rows).
fn equilibrium_residual(sys: &System, x: &[f64]) -> f64 {
    let kx = sys.apply(x);
    (0..kx.len()).filter(|&i| sys.rows[i].kind.is_equilibrium()).map(|i| (kx[i] - sys.b[i]).abs()).fold(0.0, f64::max)
}

/// ADMM to tight tolerances on the same system as clarabel.
fn admm_tight(sys: &System, fabric: &Fabric, mu: Option<f64>) -> (Vec<Vec3>, AdmmOutput) {
    let w = row_weights(sys, Weighting::Measurement);
    let params = AdmmParams { eps_rel: 1e-8, ..AdmmParams::default() };
    let out = admm::solve(sys, fabric, &w, mu, 0.0, &params).unwrap();
    assert!(out.converged, "μ={mu:?}: ADMM did not converge in {} iterations", out.iterations);
    (sys.forces(&out.x), out)
}

/// The noisy cases both ADMMs are checked on against clarabel: 3D Coulomb, no tension only,
/// frictionless, 2D Coulomb. Noisy stresses, so that the constraints are active at many contacts.
fn noisy_cases() -> Vec<(Dim, usize, Option<f64>, Fabric, System)> {
    [(Dim::Three, 200, Some(0.5)), (Dim::Three, 150, None), (Dim::Three, 150, Some(0.0)), (Dim::Two, 200, Some(0.3))]
        .into_iter()
        .map(|(dim, n, mu)| {
            let p = SynthParams { dim, n_grains: n, friction: mu.unwrap_or(0.5), seed: 5, ..SynthParams::default() };
            let syn = generate(&p).unwrap();
            let mut pn = p.clone();
            pn.noise = Some(Noise { std: NoiseStd::Relative(0.05) });
            let noisy = perturb_stresses(&syn, &pn, 17).unwrap();
            let sys = assemble(&syn.fabric, &noisy, &AssembleParams::default());
            (dim, n, mu, syn.fabric, sys)
        })
        .collect()
}

#[test]
fn admm_matches_clarabel_with_noise_in_2d_and_3d() {
    // The two solvers must agree on a non-trivial optimum, not just on the (admissible) truth.
    for (dim, n, mu, fabric, sys) in noisy_cases() {
        let reference = conic(&sys, &fabric, mu, ConicSolver::Clarabel);
        let (forces, out) = admm_tight(&sys, &fabric, mu);
        let d = rel_diff(&forces, &reference.forces);
        let v = cone_violation(&fabric, &forces, mu);
        let imbalance = equilibrium_residual(&sys, &out.x);
        eprintln!(
            "{dim:?} {n} grains μ={mu:?}: ADMM vs clarabel {d:.2e}, cone violation {v:.1e}, equilibrium residual {imbalance:.1e} (clarabel {:.1e}), {} iterations, {} CG steps",
            reference.equilibrium_residual, out.iterations, out.inner_iterations
        );
        assert!(d < 1e-5, "{dim:?} μ={mu:?}: ADMM differs from clarabel by {d:.2e}");
        assert!(v < 1e-6, "{dim:?} μ={mu:?}: cone violated by {v:.2e} of the largest force");
        // Equilibrium is kept exactly (projection onto K_e x = b_e), not to the ADMM tolerance.
        assert!(imbalance < 1e-10, "equilibrium residual {imbalance:.2e}");
    }
}

/// Noise-free stresses of an admissible network (μ = 0.5, 250 grains): the truth is the unique
/// optimum (zero misfit).
fn exact_network() -> (grainforce::synth::Synthetic, System) {
    let p = SynthParams { dim: Dim::Three, n_grains: 250, friction: 0.5, seed: 3, ..SynthParams::default() };
    let syn = generate(&p).unwrap();
    let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
    (syn, sys)
}

#[test]
fn admm_recovers_exact_admissible_networks() {
    let (syn, sys) = exact_network();
    let (forces, out) = admm_tight(&sys, &syn.fabric, Some(0.5));
    let err = max_rel_error(&forces, &syn.true_forces);
    eprintln!("250 grains, noise-free: max force error {err:.2e}, {} iterations", out.iterations);
    assert!(err < 1e-5, "max force error {err:.2e}");
    // Through `solve` with its default (looser) tolerance, the status says which solver ran.
    let sol = conic(&sys, &syn.fabric, Some(0.5), ConicSolver::Admm);
    assert!(sol.conic_status.as_deref().unwrap_or("").contains("ADMM"), "{:?}", sol.conic_status);
    assert!(max_rel_error(&sol.forces, &syn.true_forces) < 1e-4);
    // Small systems: auto is the interior point.
    let auto = conic(&sys, &syn.fabric, Some(0.5), ConicSolver::Auto);
    assert!(!auto.conic_status.as_deref().unwrap_or("").contains("ADMM"), "{:?}", auto.conic_status);
}

#[test]
fn admm_reports_non_convergence_instead_of_a_wrong_answer() {
    let p = SynthParams { dim: Dim::Three, n_grains: 100, friction: 0.5, seed: 3, ..SynthParams::default() };
    let syn = generate(&p).unwrap();
    let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
    let w = row_weights(&sys, Weighting::Measurement);
    let out = admm::solve(&sys, &syn.fabric, &w, Some(0.5), 0.0, &AdmmParams { max_iterations: 2, ..AdmmParams::default() }).unwrap();
    assert!(!out.converged);
    assert_eq!(out.iterations, 2);
    assert!(out.primal_residual > 0.0 && out.dual_residual > 0.0);
}

/// ADMM over grains to tight tolerances.
fn consensus_tight(sys: &System, fabric: &Fabric, mu: Option<f64>) -> (Vec<Vec3>, AdmmOutput) {
    let w = row_weights(sys, Weighting::Measurement);
    let params = AdmmParams { eps_rel: 1e-9, max_iterations: 200_000, ..AdmmParams::default() };
    let out = consensus::solve(sys, fabric, &w, mu, 0.0, &params).unwrap().expect("every cone closed-form");
    assert!(out.converged, "μ={mu:?}: ADMM over grains did not converge in {} iterations", out.iterations);
    (sys.forces(&out.x), out)
}

#[test]
fn admm_over_grains_matches_clarabel_with_noise_in_2d_and_3d() {
    // As for the projector ADMM, with every cone kind (Coulomb, no tension only, frictionless; 3D
    // and 2D; smooth walls with known totals as boundary nodes).
    for (dim, n, mu, fabric, sys) in noisy_cases() {
        let reference = conic(&sys, &fabric, mu, ConicSolver::Clarabel);
        let (forces, out) = consensus_tight(&sys, &fabric, mu);
        let d = rel_diff(&forces, &reference.forces);
        let v = cone_violation(&fabric, &forces, mu);
        let imbalance = equilibrium_residual(&sys, &out.x);
        eprintln!("{dim:?} {n} grains μ={mu:?}: ADMM over grains vs clarabel {d:.2e}, cone violation {v:.1e}, equilibrium residual {imbalance:.1e}, {} iterations", out.iterations);
        assert!(d < 1e-5, "{dim:?} μ={mu:?}: differs from clarabel by {d:.2e}");
        // Every cone is kept exactly (closed-form projection), and equilibrium to the primal
        // residual: K_e z − b_e = E_p(z − y_p) grain by grain.
        assert!(v < 1e-12, "{dim:?} μ={mu:?}: cone violated by {v:.2e} of the largest force");
        assert!(imbalance < 1e-7, "equilibrium residual {imbalance:.2e}");
    }
}

#[test]
fn admm_over_grains_acceleration_changes_the_speed_not_the_answer() {
    // Anderson acceleration only extrapolates the ADMM's state between rounds: the plain ADMM
    // (memory 0) and the accelerated one reach the same minimiser, the second in far fewer steps.
    for (dim, n, mu, fabric, sys) in noisy_cases().into_iter().filter(|c| c.2 == Some(0.5) || c.0 == Dim::Two) {
        let w = row_weights(&sys, Weighting::Measurement);
        let run = |memory: usize| {
            let params = AdmmParams { eps_rel: 1e-9, max_iterations: 200_000, anderson_memory: memory, ..AdmmParams::default() };
            let out = consensus::solve(&sys, &fabric, &w, mu, 0.0, &params).unwrap().expect("every cone closed-form");
            assert!(out.converged, "memory {memory}: {} iterations", out.iterations);
            out
        };
        let (plain, fast) = (run(0), run(10));
        let d = rel_diff(&sys.forces(&fast.x), &sys.forces(&plain.x));
        eprintln!("{dim:?} {n} grains μ={mu:?}: plain {} iterations, accelerated {}, difference {d:.1e}", plain.iterations, fast.iterations);
        assert!(d < 1e-6, "{dim:?}: the accelerated answer differs by {d:.2e}");
        assert!(2 * fast.iterations <= plain.iterations, "{dim:?}: {} accelerated against {} plain iterations", fast.iterations, plain.iterations);
    }
}

#[test]
fn admm_over_grains_recovers_exact_admissible_networks() {
    let (syn, sys) = exact_network();
    let (forces, out) = consensus_tight(&sys, &syn.fabric, Some(0.5));
    let err = max_rel_error(&forces, &syn.true_forces);
    eprintln!("250 grains, noise-free: max force error {err:.2e}, {} iterations", out.iterations);
    assert!(err < 1e-5, "max force error {err:.2e}");
    // Through `solve` (--conic-solver admm), with the default tolerance.
    let sol = conic(&sys, &syn.fabric, Some(0.5), ConicSolver::Admm);
    assert!(sol.conic_status.as_deref().unwrap_or("").contains("ADMM over grains"), "{:?}", sol.conic_status);
    let e = max_rel_error(&sol.forces, &syn.true_forces);
    eprintln!("default tolerance: {e:.2e}, {:?}", sol.conic_status);
    assert!(e < 1e-4, "{e:.2e}");
}

#[test]
fn admm_over_grains_leaves_prescribed_components_to_the_projector_admm() {
    // A prescribed component makes a contact's cone an affine slice, not closed-form in its
    // unknowns: `consensus::solve` declines, and `solve` runs the projector ADMM instead.
    let p = SynthParams { dim: Dim::Three, n_grains: 120, friction: 0.5, seed: 4, ..SynthParams::default() };
    let mut syn = generate(&p).unwrap();
    let k = syn.fabric.contacts.iter().position(|c| matches!(c.b, grainforce::fabric::Partner::Grain(_))).unwrap();
    let f = syn.true_forces[k];
    syn.fabric.contacts[k].prescribed[0] = Some(f.x);
    let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
    let w = row_weights(&sys, Weighting::Measurement);
    assert!(consensus::solve(&sys, &syn.fabric, &w, Some(0.5), 0.0, &AdmmParams::default()).unwrap().is_none());
    let sol = conic(&sys, &syn.fabric, Some(0.5), ConicSolver::Admm);
    let status = sol.conic_status.as_deref().unwrap_or("");
    assert!(status.contains("ADMM") && status.contains("CG steps"), "{status}");
    assert!(max_rel_error(&sol.forces, &syn.true_forces) < 1e-4);
}

#[test]
fn admm_over_grains_reports_non_convergence() {
    let p = SynthParams { dim: Dim::Three, n_grains: 100, friction: 0.5, seed: 3, ..SynthParams::default() };
    let syn = generate(&p).unwrap();
    let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
    let w = row_weights(&sys, Weighting::Measurement);
    let out = consensus::solve(&sys, &syn.fabric, &w, Some(0.5), 0.0, &AdmmParams { max_iterations: 3, ..AdmmParams::default() }).unwrap().unwrap();
    assert!(!out.converged);
    assert_eq!(out.iterations, 3);
    assert!(out.primal_residual > 0.0 && out.dual_residual > 0.0);
}

#[test]
fn admm_over_grains_takes_contacts_prescribed_to_zero() {
    // Contacts known to be open (every component prescribed 0) have no unknowns and no cone; a
    // grain whose contacts are all such keeps no copy. The answer still matches clarabel's.
    let p = SynthParams { dim: Dim::Three, n_grains: 150, friction: 0.5, seed: 6, ..SynthParams::default() };
    let mut syn = generate(&p).unwrap();
    let mut pn = p.clone();
    pn.noise = Some(Noise { std: NoiseStd::Relative(0.05) });
    let noisy = perturb_stresses(&syn, &pn, 18).unwrap();
    let open: Vec<usize> = (0..syn.fabric.contacts.len()).step_by(13).collect();
    for &k in &open {
        syn.fabric.contacts[k].prescribed = [Some(0.0); 3];
    }
    let sys = assemble(&syn.fabric, &noisy, &AssembleParams::default());
    let reference = conic(&sys, &syn.fabric, Some(0.5), ConicSolver::Clarabel);
    let (forces, out) = consensus_tight(&sys, &syn.fabric, Some(0.5));
    let d = rel_diff(&forces, &reference.forces);
    eprintln!("{} open contacts: ADMM over grains vs clarabel {d:.2e}, {} iterations", open.len(), out.iterations);
    assert!(d < 1e-5, "differs from clarabel by {d:.2e}");
    assert!(open.iter().all(|&k| forces[k] == Vec3::zeros()));
}

#[test]
fn both_admms_agree_with_tikhonov() {
    // With τ > 0 both splittings minimise ½‖W_s(K_s x − b_s)‖² + ½τ‖x‖² (clarabel's epigraph form,
    // ‖·‖ + ½τ‖x‖², is another problem once τ > 0), so they are each other's reference.
    let (_, _, mu, fabric, sys) = noisy_cases().swap_remove(0);
    let w = row_weights(&sys, Weighting::Measurement);
    let tau = 0.05;
    let projector = admm::solve(&sys, &fabric, &w, mu, tau, &AdmmParams { eps_rel: 1e-8, ..AdmmParams::default() }).unwrap();
    let grains = consensus::solve(&sys, &fabric, &w, mu, tau, &AdmmParams { eps_rel: 1e-9, max_iterations: 200_000, ..AdmmParams::default() }).unwrap().unwrap();
    assert!(projector.converged, "projector ADMM: {} iterations", projector.iterations);
    assert!(grains.converged, "ADMM over grains: {} iterations", grains.iterations);
    let (a, b) = (sys.forces(&grains.x), sys.forces(&projector.x));
    let d = rel_diff(&a, &b);
    // And τ pulls the forces towards zero: the answer differs from the τ = 0 one.
    let plain = consensus::solve(&sys, &fabric, &w, mu, 0.0, &AdmmParams { eps_rel: 1e-9, max_iterations: 200_000, ..AdmmParams::default() }).unwrap().unwrap();
    let shrink = rel_diff(&a, &sys.forces(&plain.x));
    eprintln!("τ = {tau}: ADMM over grains vs projector ADMM {d:.2e} ({} / {} iterations); change from τ = 0: {shrink:.2e}", grains.iterations, projector.iterations);
    assert!(d < 1e-5, "{d:.2e}");
    assert!(shrink > 1e-4, "τ had no effect ({shrink:.2e})");
}

#[test]
fn conic_solvers_name_every_contact_without_a_normal() {
    // Both conic solvers need each contact's normal; the error counts all that lack one and names
    // the first.
    let p = SynthParams { dim: Dim::Three, n_grains: 60, friction: 0.5, seed: 2, ..SynthParams::default() };
    let mut syn = generate(&p).unwrap();
    let inner: Vec<usize> = (0..syn.fabric.contacts.len()).filter(|&k| matches!(syn.fabric.contacts[k].b, grainforce::fabric::Partner::Grain(_))).take(3).collect();
    for &k in &inner {
        syn.fabric.contacts[k].normal = None;
    }
    let first = syn.fabric.describe_contact(inner[0]);
    let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
    for solver in [ConicSolver::Clarabel, ConicSolver::Admm] {
        let p = SolveParams { method: Method::Conic { friction: Some(0.5) }, conic_solver: solver, ..Default::default() };
        let e = solve(&sys, &syn.fabric, &p).err().expect("normals are missing").to_string();
        assert!(e.contains("3 contact(s) have none") && e.contains(&first), "{solver:?}: {e}");
    }
}

#[test]
fn exact_balance_of_an_unfinished_admm_iterate_keeps_the_cones() {
    // Stopped early, the ADMM over grains' consensus is out of balance by ~1e-4; the balance step
    // must bring every grain to round-off, keep every cone exactly, and move the forces by little
    // more than the imbalance (not by the size of the forces).
    use grainforce::solve::polish;
    for (dim, n, mu, fabric, sys) in noisy_cases() {
        let w = row_weights(&sys, Weighting::Measurement);
        let c = consensus::prepare(&sys, &fabric, &w, mu).unwrap().unwrap();
        let cones = c.cones().to_vec();
        let out = c.solve(0.0, &AdmmParams { max_iterations: 200, ..AdmmParams::default() });
        let mut x = out.x.clone();
        let before = equilibrium_residual(&sys, &x);
        let rep = polish::balance(&sys, &cones, &mut x);
        let after = equilibrium_residual(&sys, &x);
        let xmax = x.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let moved = x.iter().zip(&out.x).fold(0.0f64, |a, (p, q)| a.max((p - q).abs()));
        let v = cone_violation(&fabric, &sys.forces(&x), mu);
        eprintln!("{dim:?} {n} grains μ={mu:?}: imbalance {before:.1e} → {after:.1e} ({} rounds, {} CGLS steps), moved {moved:.1e}, cone violation {v:.1e}", rep.rounds, rep.cgls_iterations);
        assert!(before > 1e-7, "{dim:?}: already balanced ({before:.1e}): the test needs an unfinished iterate");
        assert!(after <= 1e-11 * xmax, "{dim:?}: still out of balance by {after:.2e}");
        assert!((rep.before - before).abs() <= 1e-12 && (rep.after - after).abs() <= 1e-12, "{rep:?}");
        assert!(v < 1e-12, "{dim:?}: cone violated by {v:.2e}");
        assert!(moved <= 100.0 * before, "{dim:?}: moved by {moved:.2e} for an imbalance of {before:.2e}");
        // A balanced answer is left as it is.
        let mut again = x.clone();
        let rep2 = polish::balance(&sys, &cones, &mut again);
        assert_eq!(rep2.rounds, 0, "{rep2:?}");
        assert_eq!(again, x);
    }
}

#[test]
fn a_solve_reports_its_progress_to_the_hook_of_its_thread() {
    // `grainforce solve` draws a spinner from these reports: the ADMM over grains after every
    // round (iterations rising, residuals over their tolerance falling to ≤ 1 at the stop), and
    // nothing changes in the answer.
    use grainforce::solve::progress::{with_progress, SolveProgress};
    use std::cell::RefCell;
    use std::rc::Rc;
    let (_, _, mu, fabric, sys) = noisy_cases().into_iter().find(|c| c.0 == Dim::Three).expect("a 3D case");
    let p = SolveParams { method: Method::Conic { friction: mu }, conic_solver: ConicSolver::Admm, ..Default::default() };
    let seen: Rc<RefCell<Vec<SolveProgress>>> = Rc::default();
    let s = seen.clone();
    let with = with_progress(move |r| s.borrow_mut().push(*r), || solve(&sys, &fabric, &p)).expect("solve");
    let without = solve(&sys, &fabric, &p).expect("solve");
    assert_eq!(with.x, without.x);
    let admm: Vec<(usize, f64, f64)> = seen.borrow().iter().filter_map(|r| match *r { SolveProgress::Admm { iterations, primal, dual, .. } => Some((iterations, primal, dual)), _ => None }).collect();
    assert!(admm.len() >= 3, "{admm:?}");
    assert!(admm.windows(2).all(|w| w[1].0 > w[0].0), "iterations rise: {admm:?}");
    let (first, last) = (admm[0], admm[admm.len() - 1]);
    assert!(first.1.max(first.2) > 1.0, "not converged after the first round: {first:?}");
    eprintln!("{} reports, first {first:?}, last {last:?}", admm.len());
}

/// The fabric with its grains in reverse order and its contacts in a scrambled one (ids, points
/// and stresses unchanged), with the permutation of the contacts.
fn reordered(fabric: &Fabric, stresses: &grainforce::fabric::GrainStresses) -> (Fabric, grainforce::fabric::GrainStresses, Vec<usize>) {
    use grainforce::fabric::{ContactRecord, FabricSources, GrainStresses, Partner, PartnerRef};
    let ng = fabric.grains.len();
    let grains: Vec<_> = fabric.grains.iter().rev().cloned().collect();
    let nc = fabric.contacts.len();
    // A fixed scramble: c ↦ (7919 c) mod nc is a permutation when nc is not a multiple of 7919.
    assert!(nc % 7919 != 0);
    let order: Vec<usize> = (0..nc).map(|c| (7919 * c) % nc).collect();
    let records = order
        .iter()
        .map(|&ci| {
            let c = &fabric.contacts[ci];
            ContactRecord {
                id: c.id,
                grain_a: fabric.grains[c.a].id,
                grain_b: match c.b {
                    Partner::Grain(b) => PartnerRef::Grain(fabric.grains[b].id),
                    Partner::Boundary(b) => PartnerRef::Boundary(fabric.boundaries[b].name.clone()),
                },
                point: c.point,
                normal: c.normal,
                area: c.area,
                prescribed: c.prescribed,
                line: None,
            }
        })
        .collect();
    let f = Fabric::new(fabric.dim, grains, records, fabric.boundaries.clone(), &FabricSources::generated()).unwrap();
    let s = GrainStresses { stress: (0..ng).rev().map(|g| stresses.stress[g]).collect(), std: (0..ng).rev().map(|g| stresses.std[g]).collect(), noise_shape: (0..ng).rev().map(|g| stresses.noise_shape.get(g).cloned().flatten()).collect() };
    (f, s, order)
}

#[test]
fn admm_over_grains_does_not_depend_on_the_order_of_the_input() {
    // The ADMM over grains numbers nodes and unknowns in its own (Morton) order, and maps the
    // answer back: the same packing given in another order gives the same forces, contact by
    // contact (8e-15 measured: only ties of the order, and so a few sums, run otherwise).
    let p = SynthParams { dim: Dim::Three, n_grains: 300, seed: 11, ..SynthParams::default() };
    let syn = generate(&p).unwrap();
    let mut pn = p.clone();
    pn.noise = Some(Noise { std: NoiseStd::Relative(0.05) });
    let noisy = perturb_stresses(&syn, &pn, 23).unwrap();
    let sys = assemble(&syn.fabric, &noisy, &AssembleParams::default());
    let (f2, s2, order) = reordered(&syn.fabric, &noisy);
    let sys2 = assemble(&f2, &s2, &AssembleParams::default());
    let mu = Some(0.5);
    let (a, _) = consensus_tight(&sys, &syn.fabric, mu);
    let (b, _) = consensus_tight(&sys2, &f2, mu);
    // Contact k of the reordered fabric is contact order[k] of the original.
    let b_orig: Vec<Vec3> = {
        let mut v = vec![Vec3::zeros(); b.len()];
        for (k, &ci) in order.iter().enumerate() {
            assert_eq!(f2.contacts[k].id, syn.fabric.contacts[ci].id);
            v[ci] = b[k];
        }
        v
    };
    let d = rel_diff(&b_orig, &a);
    let reference = conic(&sys, &syn.fabric, mu, ConicSolver::Clarabel);
    let to_ref = rel_diff(&a, &reference.forces);
    eprintln!("reordered input: {d:.2e} from the original order's forces ({to_ref:.2e} from clarabel's)");
    assert!(d < 1e-10, "the reordered input's forces differ by {d:.2e}");
    assert!(to_ref < 1e-5, "{to_ref:.2e} from clarabel");
}
