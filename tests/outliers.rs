//! Fit quality, outlier flagging with the iterative re-solve, force uncertainties (issue 6), on
//! generated packings whose true forces are known.

use grainforce::diagnostics::{fit_and_flag, force_std, FitOutcome, FlagOptions, FlagRule, Leverage, NoiseScale};
use grainforce::fabric::{Dim, GrainStresses};
use grainforce::solve::{Method, SolveParams};
use grainforce::synth::{generate, perturb_stresses, Admissibility, Noise, NoiseStd, SynthParams, Synthetic};
use grainforce::tensor::{Mat3, Stress, Vec3};

/// A packing with exact forces and its noise std: 1% of the mean grain stress norm.
fn packing(dim: Dim, n: usize, seed: u64) -> (Synthetic, SynthParams, f64) {
    let stress = if dim == Dim::Two { Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, 0.0)) } else { Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, -1e5)) };
    let p = SynthParams { dim, n_grains: n, seed, boundary_stress: stress, admissibility: Admissibility::Exact, ..Default::default() };
    let syn = generate(&p).expect("packing");
    let norms: Vec<f64> = syn.true_stress.iter().map(Stress::norm).filter(|v| *v > 0.0).collect();
    let s = 0.01 * norms.iter().sum::<f64>() / norms.len() as f64;
    (syn, p, s)
}

/// Noisy stresses (std `s`) for `syn`, from `noise_seed`.
fn noisy(syn: &Synthetic, p: &SynthParams, s: f64, noise_seed: u64) -> GrainStresses {
    let q = SynthParams { noise: Some(Noise { std: NoiseStd::Absolute(s) }), corrupt: None, ..p.clone() };
    perturb_stresses(syn, &q, noise_seed).expect("noise")
}

#[path = "common/corrupt.rs"]
mod corrupt;
use corrupt::{corrupt, Mode};

fn eq_params() -> SolveParams {
    SolveParams { method: Method::Equilibrium, ..Default::default() }
}

/// Detection and false-flag rates of an outcome.
fn rates(out: &FitOutcome, corrupted: &[usize], measured: usize) -> (f64, f64) {
    let flagged = out.flagged();
    let hit = corrupted.iter().filter(|g| flagged.contains(g)).count();
    let false_flags = flagged.iter().filter(|g| !corrupted.contains(g)).count();
    (hit as f64 / corrupted.len().max(1) as f64, false_flags as f64 / (measured - corrupted.len()) as f64)
}

/// RMS force error relative to the RMS true force.
fn force_error(f: &[Vec3], truth: &[Vec3]) -> f64 {
    let num: f64 = f.iter().zip(truth).map(|(a, b)| (a - b).norm_squared()).sum();
    let den: f64 = truth.iter().map(|b| b.norm_squared()).sum();
    (num / den).sqrt()
}

/// Detection at 20× the noise with the iterative re-solve, and the force error after it.
fn detection_at_20x(dim: Dim, n: usize, seeds: &[u64], params: &SolveParams) {
    for &seed in seeds {
        let (syn, p, s) = packing(dim, n, seed);
        let mut st = noisy(&syn, &p, s, seed + 100);
        let measured = st.stress.iter().flatten().count();
        let bad = corrupt(&mut st, &syn.true_stress, dim, Mode::Additive, 20.0, s, n / 20, seed + 200);
        let out = fit_and_flag(&syn.fabric, &st, params, &FlagOptions { force_std: false, ..Default::default() }).unwrap();
        let (det, ff) = rates(&out, &bad, measured);
        let clean = fit_and_flag(&syn.fabric, &noisy(&syn, &p, s, seed + 100), params, &FlagOptions { flag: false, force_std: false, ..Default::default() }).unwrap();
        let (e_out, e_clean) = (force_error(&out.solution.forces, &syn.true_forces), force_error(&clean.solution.forces, &syn.true_forces));
        eprintln!("{dim:?} seed {seed} {}: detection {det:.3}, false flags {ff:.4}, solves {:?}, force error {e_out:.4} vs {e_clean:.4} uncorrupted", params.method, out.flagged_per_iteration);
        let missed: Vec<_> = bad.iter().filter(|g| !out.flagged().contains(g)).map(|&g| (g, out.grains[g].dof, out.grains[g].chi2, syn.fabric.contacts_per_grain()[g])).collect();
        assert!(det >= 0.95, "{dim:?} seed {seed}: detection {det}, missed (grain, dof, χ², contacts) {missed:?}");
        assert!(ff <= 0.01, "{dim:?} seed {seed}: false flags {ff}");
        assert!(e_out <= 1.2 * e_clean, "{dim:?} seed {seed}: force error {e_out} vs {e_clean} without corruption");
        // Flagged grains are predicted by the rest; for the corrupted ones the prediction is much
        // nearer the truth than the measurement (a false flag's measurement is only noisy).
        for g in out.flagged() {
            let pred = out.grains[g].predicted.expect("flagged grains are predicted");
            if !bad.contains(&g) {
                continue;
            }
            assert!((pred.0 - syn.true_stress[g].0).norm() < 0.5 * (st.stress[g].unwrap().0 - syn.true_stress[g].0).norm(), "grain {g}");
        }
        // Without the re-solve the corruption costs accuracy: the test above can fail.
        let single = fit_and_flag(&syn.fabric, &st, params, &FlagOptions { flag: false, force_std: false, ..Default::default() }).unwrap();
        assert!(force_error(&single.solution.forces, &syn.true_forces) > 1.2 * e_clean);
    }
}

#[test]
fn flags_corrupted_grains_at_20x_noise_2d() {
    detection_at_20x(Dim::Two, 300, &[1, 2], &eq_params());
    detection_at_20x(Dim::Two, 300, &[3], &SolveParams::default());
}

#[test]
fn flags_corrupted_grains_at_20x_noise_3d() {
    detection_at_20x(Dim::Three, 150, &[4, 5], &eq_params());
}

#[test]
fn other_corruptions_at_20x_are_flagged() {
    // A strain multiplied, rotated, swapped: each changes the stress by ~20 noise std (swap: by
    // the difference of two grains' stresses, which is larger).
    let (syn, p, s) = packing(Dim::Two, 300, 8);
    for (i, mode) in [Mode::Scale, Mode::Rotate, Mode::Swap].into_iter().enumerate() {
        let mut st = noisy(&syn, &p, s, 40 + i as u64);
        let measured = st.stress.iter().flatten().count();
        let bad = corrupt(&mut st, &syn.true_stress, Dim::Two, mode, 20.0, s, 14, 50 + i as u64);
        // A rotation barely changes a near-isotropic stress: keep only the grains whose
        // measurement moved by at least 10 noise std.
        let moved: Vec<usize> = bad.iter().copied().filter(|&g| (st.stress[g].unwrap().0 - syn.true_stress[g].0).norm() > 10.0 * s * 3f64.sqrt()).collect();
        let out = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { force_std: false, ..Default::default() }).unwrap();
        let flagged = out.flagged();
        let det = moved.iter().filter(|g| flagged.contains(g)).count() as f64 / moved.len().max(1) as f64;
        let ff = flagged.iter().filter(|g| !bad.contains(g)).count() as f64 / (measured - bad.len()) as f64;
        eprintln!("{mode:?}: {} of {} moved by > 10 std; detection {det:.3}, false flags {ff:.4}", moved.len(), bad.len());
        assert!(det >= 0.9 && ff <= 0.01, "{mode:?}: detection {det}, false flags {ff}");
    }
}

#[test]
fn clean_misfits_follow_chi_square() {
    // Pure noise with the right std: misfit = χ²/dof has mean 1, and a single pass at α = 0.01
    // flags about 1% of the grains.
    let (syn, p, s) = packing(Dim::Two, 300, 21);
    let (mut sum, mut cnt, mut flagged) = (0.0, 0usize, 0usize);
    for k in 0..4 {
        let st = noisy(&syn, &p, s, 300 + k);
        let opts = FlagOptions { flag: false, force_std: false, rule: FlagRule::ChiSquare { alpha: 0.01 }, ..Default::default() };
        let out = fit_and_flag(&syn.fabric, &st, &eq_params(), &opts).unwrap();
        for g in &out.grains {
            if let Some(m) = g.misfit {
                sum += m * g.dof as f64;
                cnt += g.dof;
            }
        }
        flagged += out.flagged().len();
        assert!((out.noise_scale - 1.0).abs() < 1e-15 && (out.noise_scale_estimate - 1.0).abs() < 0.15, "{}", out.noise_scale_estimate);
    }
    let mean = sum / cnt as f64;
    let rate = flagged as f64 / 1200.0;
    eprintln!("mean χ² per dof {mean:.4}, single-pass flag rate at α = 0.01: {rate:.4}");
    // χ² over ~3000 dof: the mean has a std of √(2/3000) ≈ 0.026.
    assert!((mean - 1.0).abs() < 0.08, "{mean}");
    assert!((0.002..0.025).contains(&rate), "{rate}");
    // With the std understated 3×, the robust scale finds it.
    let mut st = noisy(&syn, &p, s, 400);
    st.std.iter_mut().for_each(|v| *v = v.map(|x| x / 3.0));
    let out = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { flag: false, force_std: false, noise: NoiseScale::Robust, ..Default::default() }).unwrap();
    assert!((out.noise_scale - 3.0).abs() < 0.45, "{}", out.noise_scale);
}

/// Fraction of true force components within ±2σ over a Monte-Carlo of the noise.
fn coverage(dim: Dim, n: usize, params: &SolveParams, draws: u64) -> f64 {
    let (syn, p, s) = packing(dim, n, 31);
    let st0 = noisy(&syn, &p, s, 1000);
    let out = fit_and_flag(&syn.fabric, &st0, params, &FlagOptions { flag: false, ..Default::default() }).unwrap();
    let sd = out.force_std.clone().unwrap();
    // The stds depend on the geometry and the stated noise only, not on the draw.
    let sys = grainforce::assemble::assemble(&syn.fabric, &st0, &Default::default());
    let direct = force_std(&sys, params, 1.0).unwrap();
    for (a, b) in sd.iter().zip(&direct) {
        assert!((a - b).norm() <= 1e-9 * b.norm().max(1e-300));
    }
    let (mut inside, mut total) = (0usize, 0usize);
    for k in 0..draws {
        let st = noisy(&syn, &p, s, 2000 + k);
        let sys = grainforce::assemble::assemble(&syn.fabric, &st, &Default::default());
        let sol = grainforce::solve::solve(&sys, &syn.fabric, &SolveParams { skip_analysis: true, ..*params }).unwrap();
        for ((f, t), sdv) in sol.forces.iter().zip(&syn.true_forces).zip(&sd) {
            for c in 0..dim.n() {
                if sdv[c] > 0.0 {
                    total += 1;
                    inside += usize::from((f[c] - t[c]).abs() <= 2.0 * sdv[c]);
                }
            }
        }
    }
    inside as f64 / total as f64
}

#[test]
fn force_std_is_calibrated() {
    for (dim, n, params) in [(Dim::Two, 200, eq_params()), (Dim::Two, 200, SolveParams::default()), (Dim::Three, 100, eq_params())] {
        let c = coverage(dim, n, &params, 40);
        eprintln!("{dim:?} {}: {c:.4} of true forces within ±2σ", params.method);
        // Gaussian: 0.9545; the issue asks for 0.9–0.99.
        assert!((0.93..0.975).contains(&c), "{dim:?} {}: coverage {c}", params.method);
    }
}

#[test]
fn influence_and_prediction_match_explicit_re_solves() {
    // For a flagged grain g: (1) reinstating its stress rows by an explicit re-solve changes ⟨σ⟩
    // by the reported influence (Woodbury); (2) with equal stds the equilibrium estimator is a
    // projection, so g's prediction statistic equals its deletion statistic when present.
    // Exact because the re-solve keeps the weights of `out`'s system (`weight_std`): normalised
    // by the median of its own measured stds, the boundary-total rows (which have none) would
    // change weight relative to the stress rows.
    let (syn, p, s) = packing(Dim::Two, 200, 61);
    assert!(syn.fabric.boundaries.iter().any(|b| b.total_force.is_some()), "known boundary totals");
    let mut st = noisy(&syn, &p, s, 62);
    corrupt(&mut st, &syn.true_stress, Dim::Two, Mode::Additive, 20.0, s, 6, 63);
    let vol = syn.volume;
    let pm = eq_params();
    let out = fit_and_flag(&syn.fabric, &st, &pm, &FlagOptions { force_std: false, volume: Some(vol), ..Default::default() }).unwrap();
    let flagged = out.flagged();
    assert!(!flagged.is_empty());
    let ap = grainforce::assemble::AssembleParams { force_scale: Some(out.system.force_scale), weight_std: out.system.weight_std };
    let base = grainforce::diagnostics::macro_stress_reconstructed(&syn.fabric, &out.solution.forces, vol);
    for &g in flagged.iter().take(3) {
        let mut st_g = st.clone();
        for &h in &flagged {
            if h != g {
                st_g.stress[h] = None;
            }
        }
        let opts = FlagOptions { flag: false, force_std: false, volume: Some(vol), assemble: ap, rule: FlagRule::ChiSquare { alpha: 1e-3 }, ..Default::default() };
        let with_g = fit_and_flag(&syn.fabric, &st_g, &pm, &opts).unwrap();
        let explicit = grainforce::diagnostics::macro_stress_reconstructed(&syn.fabric, &with_g.solution.forces, vol) - base;
        let inf = out.grains[g].influence.expect("influence of a flagged grain");
        eprintln!("grain {g}: influence {:e} explicit {:e} difference {:e}", inf.norm(), explicit.norm(), (inf - explicit).norm());
        assert!((inf - explicit).norm() <= 1e-6 * explicit.norm(), "grain {g}: {inf} vs {explicit}");
        let (a, b) = (out.grains[g].chi2.unwrap(), with_g.grains[g].chi2.unwrap());
        assert!((a - b).abs() <= 1e-6 * b, "grain {g}: prediction χ² {a} vs deletion χ² {b}");
    }
}

#[test]
fn least_squares_and_conic_give_fit_quality() {
    let (syn, p, s) = packing(Dim::Two, 120, 71);
    let mut st = noisy(&syn, &p, s, 72);
    let bad = corrupt(&mut st, &syn.true_stress, Dim::Two, Mode::Additive, 50.0, s, 4, 73);
    for params in [SolveParams::default(), SolveParams { method: Method::Conic { friction: Some(0.5) }, ..Default::default() }] {
        let out = fit_and_flag(&syn.fabric, &st, &params, &FlagOptions { force_std: false, ..Default::default() }).unwrap();
        let flagged = out.flagged();
        eprintln!("{}: flagged {flagged:?}, corrupted {bad:?}", params.method);
        assert!(bad.iter().all(|g| flagged.contains(g)), "{}: {flagged:?} vs {bad:?}", params.method);
        assert!(flagged.len() <= bad.len() + 1);
        assert!(out.flag_rule.contains("chi2inv"));
    }
}

#[test]
#[ignore]
fn timing() {
    let (syn, p, s) = packing(Dim::Three, 300, 11);
    let st = noisy(&syn, &p, s, 5);
    let t = std::time::Instant::now();
    let out = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { flag: false, force_std: false, ..Default::default() }).unwrap();
    eprintln!("3D fit {:.2}s {}", t.elapsed().as_secs_f64(), out.flagged().len());
}

#[test]
fn a_rattler_with_a_measured_stress_is_tested() {
    // A grain without contacts carries no stress: its whole measurement is the residual, so
    // χ² = Σ_c (σ_c / s)² with 3 dof; 20× the noise is flagged, and predicted as zero.
    let (syn, p, s) = packing(Dim::Two, 300, 1);
    let z = syn.fabric.contacts_per_grain();
    let r = (0..z.len()).find(|&g| z[g] == 0).expect("this packing has a rattler");
    let st = noisy(&syn, &p, s, 9);
    let out = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { flag: false, force_std: false, ..Default::default() }).unwrap();
    let v = st.stress[r].unwrap().voigt();
    let expect = [0, 1, 5].iter().map(|&c| (v[c] / s).powi(2)).sum::<f64>();
    assert_eq!(out.grains[r].dof, 3);
    assert!((out.grains[r].chi2.unwrap() - expect).abs() < 1e-9 * expect);
    let mut bad = st.clone();
    bad.stress[r] = Some(Stress(bad.stress[r].unwrap().0 + Mat3::from_diagonal(&Vec3::new(20.0 * s, -20.0 * s, 0.0))));
    let out = fit_and_flag(&syn.fabric, &bad, &eq_params(), &FlagOptions { force_std: false, ..Default::default() }).unwrap();
    assert!(out.grains[r].flagged);
    assert!(out.grains[r].predicted.unwrap().norm() == 0.0);
}

/// [`Leverage::Sampled`] against the exact residual covariances on a 3D packing (least squares
/// and hard equilibrium): the degrees of freedom are the same grain by grain, and the χ² of each
/// grain scatters about the exact one with the spread the Wishart law of `Ĉ_G` predicts
/// (relative `≈ √(2/s)`-ish per grain), shrinking as `1/√s`; the median ratio is 1 within a few
/// percent.
#[test]
fn sampled_covariances_approach_the_exact_ones() {
    let (syn, p, s) = packing(Dim::Three, 300, 5);
    let st = noisy(&syn, &p, s, 500);
    for params in [SolveParams::default(), eq_params()] {
        let run = |leverage| fit_and_flag(&syn.fabric, &st, &params, &FlagOptions { flag: false, force_std: false, noise: NoiseScale::Known, leverage, ..Default::default() }).unwrap();
        let exact = run(Leverage::Exact);
        let mut spreads = Vec::new();
        for samples in [96, 384, 1536] {
            let sampled = run(Leverage::Sampled { samples, seed: 3 });
            let mut ratios = Vec::new();
            for (e, l) in exact.grains.iter().zip(&sampled.grains) {
                assert_eq!(e.dof, l.dof, "the sampled covariance has the exact null space");
                if let (Some(ce), Some(cl)) = (e.chi2, l.chi2) {
                    if ce > 1e-3 {
                        ratios.push(cl / ce);
                    }
                }
            }
            assert!(ratios.len() > 200, "{}", ratios.len());
            ratios.sort_by(f64::total_cmp);
            let median = ratios[ratios.len() / 2];
            let spread = (ratios.iter().map(|r| (r - 1.0).powi(2)).sum::<f64>() / ratios.len() as f64).sqrt();
            println!("{:?} s = {samples}: median χ²/χ²_exact {median:.4}, rms deviation {spread:.4}", params.method);
            assert!((median - 1.0).abs() < 0.08 + 1.0 / (samples as f64).sqrt(), "{median}");
            spreads.push(spread);
        }
        // 16× the samples: the spread falls by about 4 (allow 2.5).
        assert!(spreads[2] < spreads[0] / 2.5, "{spreads:?}");
        assert!(spreads[1] < 0.35, "{spreads:?}");
    }
}

/// Measurement, not a check: solve and fit times of a 3D packing of `N` grains (default 2,000),
/// sampled covariances, and with `EXACT=1` the exact ones too:
/// `N=2000 EXACT=1 cargo test --release --test outliers fit_timing -- --ignored --nocapture`.
#[test]
#[ignore]
fn fit_timing() {
    let n: usize = std::env::var("N").ok().and_then(|v| v.parse().ok()).unwrap_or(2000);
    let t = std::time::Instant::now();
    let (syn, p, s) = packing(Dim::Three, n, 11);
    let st = noisy(&syn, &p, s, 111);
    println!("gen {:.2}s", t.elapsed().as_secs_f64());
    for params in [SolveParams::default(), eq_params()] {
        let t = std::time::Instant::now();
        let sol = grainforce::solve::solve(&grainforce::assemble::assemble(&syn.fabric, &st, &Default::default()), &syn.fabric, &params).unwrap();
        println!("{:?} solve {:.2}s {}", params.method, t.elapsed().as_secs_f64(), sol.x.len());
        let t = std::time::Instant::now();
        if std::env::var("EXACT").is_ok() {
            let out = fit_and_flag(&syn.fabric, &st, &params, &FlagOptions { flag: false, force_std: false, leverage: Leverage::Exact, ..Default::default() }).unwrap();
            println!("{:?} exact fit {:.2}s ({} flagged)", params.method, t.elapsed().as_secs_f64(), out.flagged().len());
        }
        let t = std::time::Instant::now();
        let out = fit_and_flag(&syn.fabric, &st, &params, &FlagOptions { flag: false, force_std: false, leverage: Leverage::Sampled { samples: 384, seed: 1 }, ..Default::default() }).unwrap();
        println!("{:?} sampled fit {:.2}s ({} flagged)", params.method, t.elapsed().as_secs_f64(), out.flagged().len());
    }
}

#[test]
fn flags_that_alternate_between_two_sets_stop_the_iteration_and_say_so() {
    // A 3D packing where the iteration does not settle: the flags alternate between a set of 27
    // grains and one of 29 that contains it (found by a search over seeds: 3 of 36 cases of 600
    // grains with 5 % corrupted at 5, 10 and 20× the noise did, session 20). With the two
    // grains left out, their predictions fall back inside the reinstating level; with them
    // present, they exceed the threshold. The iteration stops at the first repeat (it used to run
    // to the cap of 10 solves), solves once more without the union of the two sets, and says why.
    let (syn, p, s) = packing(Dim::Three, 600, 5);
    let mut st = noisy(&syn, &p, s, 105);
    let bad = corrupt(&mut st, &syn.true_stress, Dim::Three, Mode::Additive, 10.0, s, 30, 206);
    let out = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { force_std: false, ..Default::default() }).unwrap();
    let why = out.stopped.clone().expect("not settled");
    eprintln!("{:?}: {why}", out.flagged_per_iteration);
    assert!(why.contains("alternate between two sets") && why.contains("union"), "{why}");
    assert!(out.iterations < 10, "stopped at the repeat, not at the cap: {:?}", out.flagged_per_iteration);
    // The last three proposals: B (solved with A), A (solved with B), then the union's own.
    let h = &out.flagged_per_iteration;
    let (a, b) = (h[h.len() - 2], h[h.len() - 3]);
    let flagged = out.flagged();
    assert!(flagged.len() >= a.max(b) && flagged.len() <= a + b, "the union of {a} and {b} grains: {}", flagged.len());
    assert!(why.contains(&format!("their union ({} grains)", flagged.len())), "{why}");
    // The reported flags are those the final solution was made without.
    assert!(flagged.iter().all(|&g| out.grains[g].predicted.is_some() && out.grains[g].flagged));
    let hit = bad.iter().filter(|g| flagged.contains(g)).count();
    assert!(hit * 10 >= bad.len() * 8, "most corrupted grains flagged: {hit} of {}", bad.len());
}

#[test]
fn many_strongly_corrupted_grains_do_not_swamp_the_flags() {
    // 5 % of a 3D packing corrupted at 50× the noise: before the bad grains go they distort the
    // whole fit, so that at the stated noise nearly every grain exceeds the threshold. Flags are
    // decided at the larger of the stated and the robust noise scale: the first pass takes
    // about the bad grains, and the iteration ends with all of them and few others.
    let (syn, p, s) = packing(Dim::Three, 600, 2);
    let mut st = noisy(&syn, &p, s, 102);
    let bad = corrupt(&mut st, &syn.true_stress, Dim::Three, Mode::Additive, 50.0, s, 30, 202);
    let measured = st.stress.iter().flatten().count();
    let single = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { flag: false, force_std: false, ..Default::default() }).unwrap();
    let at_stated = single.grains.iter().filter(|g| g.p_value.is_some_and(|p| p < 1e-3)).count();
    let out = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { force_std: false, ..Default::default() }).unwrap();
    let (det, ff) = rates(&out, &bad, measured);
    eprintln!("single pass: {} flagged, {at_stated} beyond the stated noise's threshold, scale {:.2}; iterated {:?}: detection {det}, false flags {ff}, {:?}", single.flagged().len(), single.noise_scale_estimate, out.flagged_per_iteration, out.stopped);
    assert!(at_stated > measured / 2, "the premise: at the stated noise most grains exceed ({at_stated} of {measured})");
    assert!(single.flagged().len() < 2 * bad.len(), "single pass: {} flags for {} bad grains", single.flagged().len(), bad.len());
    assert!(out.flagged_per_iteration[0] < 2 * bad.len(), "first pass {:?}", out.flagged_per_iteration);
    assert!(det >= 0.95 && ff * (measured - bad.len()) as f64 <= 3.0, "detection {det}, false flags {ff}");
}


#[test]
fn stated_stds_too_small_are_reported_and_do_not_flag_every_grain() {
    // A 3D packing with noise s but stds stated as s/2 (no corrupted grain): every χ² is 4× its
    // dof, so at the stated noise about every grain would be flagged. The robust scale, ≈ 2,
    // keeps the flags to a few, and the outcome says the stds look too small. With the right
    // stds it says nothing.
    let (syn, p, s) = packing(Dim::Three, 300, 8);
    let mut st = noisy(&syn, &p, s, 108);
    let right = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { force_std: false, ..Default::default() }).unwrap();
    assert!(right.noise_warning().is_none(), "{:?} (scale {})", right.noise_warning(), right.noise_scale_estimate);
    for sd in st.std.iter_mut().flatten() {
        *sd *= 0.5;
    }
    let measured = st.stress.iter().flatten().count();
    let out = fit_and_flag(&syn.fabric, &st, &eq_params(), &FlagOptions { force_std: false, ..Default::default() }).unwrap();
    let at_stated = out.grains.iter().filter(|g| g.p_value.is_some_and(|p| p < 1e-3)).count();
    eprintln!("scale {:.3}, {at_stated} of {measured} beyond at the stated std, {} flagged: {:?}", out.noise_scale_estimate, out.flagged().len(), out.noise_warning());
    assert!((out.noise_scale_estimate - 2.0).abs() < 0.2, "{}", out.noise_scale_estimate);
    assert!(at_stated > measured / 3, "the premise: {at_stated} of {measured}");
    assert!(out.flagged().len() <= 3, "{} flagged", out.flagged().len());
    let w = out.noise_warning().expect("a warning");
    assert!(w.contains("look too small") && w.contains(&format!("{:.2}×", out.noise_scale_estimate)), "{w}");
}

#[test]
fn increments_on_one_fabric_share_their_factorisations_and_get_the_same_answers() {
    // Three "increments": one fabric, the same stated std, other stresses (and 4 corrupted grains,
    // so that the flagging re-solves drop stress rows). With one cache for the three, the normal
    // matrix is factorised once; the outcomes are those of three separate fits, bit for bit (the
    // kept factor is the one a new factorisation gives).
    use grainforce::diagnostics::fit_and_flag_cached;
    use grainforce::solve::reuse::FactorCache;
    let (syn, p, s) = packing(Dim::Three, 300, 71);
    let cache = FactorCache::new();
    let params = &SolveParams::default();
    for k in 0..3 {
        // The stated std is the same in every increment: only the draw changes.
        let mut st = noisy(&syn, &p, s, 72 + k as u64);
        corrupt(&mut st, &syn.true_stress, Dim::Three, Mode::Additive, 30.0, s, 4, 73 + k as u64);
        let opts = FlagOptions { force_std: false, ..Default::default() };
        let shared = fit_and_flag_cached(&syn.fabric, &st, params, &opts, &cache).unwrap();
        let alone = fit_and_flag(&syn.fabric, &st, params, &opts).unwrap();
        assert_eq!(shared.flagged(), alone.flagged(), "increment {k}");
        assert!(!alone.flagged().is_empty(), "increment {k}: the corrupted grains are flagged");
        assert!(shared.solution.forces == alone.solution.forces, "increment {k}: the forces differ");
        let bits = |v: Vec<f64>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(shared.misfit_values()), bits(alone.misfit_values()), "increment {k}: the misfits differ");
    }
    let c = cache.counts();
    // Increment 1: the solve factorises, the fit reuses it; increments 2 and 3 reuse it for both.
    // The re-solves without the flagged grains' rows have the same pattern: at most their
    // numeric factorisation is done.
    assert_eq!(c.factorised, 1, "{c:?}");
    assert!(c.reused >= 5, "{c:?}");
}

