//! Matching diffraction grains to CT grains and fitting the frame transform, on generated sets
//! with known truth (issue 3).

use grainforce::strain::matching::*;
use grainforce::tensor::{Mat3, Vec3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Lattice spacing of the generated packings, m (grains of radius ≈ 0.2 mm).
const A: f64 = 0.5e-3;

/// A generated pair of grain sets with known correspondence.
struct Scene {
    ct: Vec<MatchPoint>,
    dif: Vec<MatchPoint>,
    /// The true grain (lattice site) of each CT / diffraction entry.
    ct_truth: Vec<usize>,
    dif_truth: Vec<usize>,
    /// Noise-free true positions of the grains present in both sets, CT frame (for the bounds).
    common_ct_positions: Vec<Vec3>,
}

impl Scene {
    fn expected_pairs(&self) -> usize {
        self.common_ct_positions.len()
    }
    /// (correct, wrong) pairs of a report.
    fn score(&self, r: &MatchReport) -> (usize, usize) {
        let ok = r.pairs.iter().filter(|p| self.ct_truth[p.0] == self.dif_truth[p.1]).count();
        (ok, r.pairs.len() - ok)
    }
}

/// A jittered `nx × ny × nz` lattice (spacing `A`, jitter ±0.2 A, so centres are ≥ 0.6 A apart,
/// a realistic packing density), seen by CT with noise `sigma_ct` and by diffraction in the frame
/// `x_dif = T⁻¹ x_ct` with noise `sigma_dif`; each set misses `missing` of the grains at random,
/// independently, and the diffraction list is shuffled.
fn scene(seed: u64, n: [usize; 3], truth: &RigidTransform, sigma_ct: f64, sigma_dif: f64, missing: f64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let origin = Vec3::new(2e-3, -1e-3, 0.5e-3);
    let mut sites = Vec::new();
    for i in 0..n[0] {
        for j in 0..n[1] {
            for k in 0..n[2] {
                let jitter =
                    Vec3::new(rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.2));
                let p = origin + (Vec3::new(i as f64, j as f64, k as f64) + jitter) * A;
                let radius = 0.2 * A * rng.random_range(0.8..1.2);
                sites.push((p, radius));
            }
        }
    }
    let nct = Normal::new(0.0, sigma_ct.max(1e-300)).unwrap();
    let ndif = Normal::new(0.0, sigma_dif.max(1e-300)).unwrap();
    let noise = |d: &Normal<f64>, rng: &mut ChaCha8Rng, s: f64| {
        if s == 0.0 {
            Vec3::zeros()
        } else {
            Vec3::new(d.sample(rng), d.sample(rng), d.sample(rng))
        }
    };
    let inv = truth.inverse();
    let mut ct = Vec::new();
    let mut ct_truth = Vec::new();
    let mut dif = Vec::new();
    let mut common = Vec::new();
    for (s, &(p, r)) in sites.iter().enumerate() {
        let in_ct = rng.random::<f64>() >= missing;
        let in_dif = rng.random::<f64>() >= missing;
        if in_ct {
            let pos = p + noise(&nct, &mut rng, sigma_ct);
            ct.push(MatchPoint { id: 1000 + s as i64, position: pos, size: Some(r) });
            ct_truth.push(s);
        }
        if in_dif {
            let pos = inv.apply(&p) + noise(&ndif, &mut rng, sigma_dif);
            dif.push((MatchPoint { id: 7 * s as i64 + 3, position: pos, size: Some(r * 1.05) }, s));
        }
        if in_ct && in_dif {
            common.push(p);
        }
    }
    dif.shuffle(&mut rng);
    let (dif, dif_truth): (Vec<MatchPoint>, Vec<usize>) = dif.into_iter().unzip();
    Scene { ct, dif, ct_truth, dif_truth, common_ct_positions: common }
}

/// Bounds on the fitted transform derived from the noise (5 standard errors of linearised least
/// squares on the common grains): for residuals `y − (R x + t)` of per-axis variance `σ²`
/// (σ² = σ_ct² + σ_dif²), a small rotation error `ω` has covariance `σ² J⁻¹` with
/// `J = Σ (|x_i|² I − x_i x_iᵀ)` over the centred positions, so `|ω| ≲ 5 σ √tr J⁻¹`; the
/// translation error at the centroid is the mean noise, `|δ| ≲ 5 σ √(3/N)`.
/// Returns (rotation bound °, translation bound m, rotation standard error °).
fn noise_bounds(s: &Scene, sigma: f64) -> (f64, f64, f64) {
    let n = s.common_ct_positions.len() as f64;
    let c = s.common_ct_positions.iter().sum::<Vec3>() / n;
    let mut j = Mat3::zeros();
    for p in &s.common_ct_positions {
        let x = p - c;
        j += Mat3::identity() * x.norm_squared() - x * x.transpose();
    }
    let rot_std = (sigma * sigma * j.try_inverse().unwrap().trace()).sqrt().to_degrees();
    (5.0 * rot_std, 5.0 * sigma * (3.0 / n).sqrt(), rot_std)
}

/// (rotation error °, translation error at the common centroid m) of `fit` against `truth`.
fn errors(s: &Scene, fit: &RigidTransform, truth: &RigidTransform) -> (f64, f64) {
    let n = s.common_ct_positions.len() as f64;
    let c_ct = s.common_ct_positions.iter().sum::<Vec3>() / n;
    let c_dif = truth.inverse().apply(&c_ct);
    (truth.angle_to_deg(fit), (fit.apply(&c_dif) - truth.apply(&c_dif)).norm())
}

fn truth_90z_tilt() -> RigidTransform {
    // 90° about z, then a 2° tilt about (1, 1, 0), and a translation of a few mm.
    let rz = RigidTransform::from_axis_angle_deg(Vec3::z(), 90.0, Vec3::zeros()).unwrap();
    let tilt =
        RigidTransform::from_axis_angle_deg(Vec3::new(1.0, 1.0, 0.0), 2.0, Vec3::new(1.2e-3, -0.4e-3, 2.0e-3)).unwrap();
    tilt.compose(&rz)
}

const SIGMA: f64 = 5e-6;

fn match_params() -> MatchParams {
    // 100 µm: 14 σ√2 of the position noise, below half the 300 µm minimum spacing.
    MatchParams { tolerance: 100e-6, ..MatchParams::default() }
}

#[test]
fn match_with_known_transform_finds_every_pair_and_no_wrong_one() {
    let truth = truth_90z_tilt();
    let s = scene(11, [16, 12, 8], &truth, SIGMA, SIGMA, 0.1);
    let r = match_grains(&s.ct, &s.dif, &truth, &match_params());
    let (ok, wrong) = s.score(&r);
    assert_eq!(wrong, 0);
    assert_eq!(ok, s.expected_pairs());
    assert!(s.expected_pairs() > 1200, "{}", s.expected_pairs());
    assert_eq!(r.unmatched_ct.len(), s.ct.len() - ok);
    assert_eq!(r.unmatched_dif.len(), s.dif.len() - ok);
    assert!(r.ambiguous.is_empty());
    assert_eq!(r.greedy_components, 0);
    // The RMS pair distance is σ√2·√3 (χ₃ of the combined noise), here within 5 %.
    let expect = (2.0f64).sqrt() * SIGMA * 3f64.sqrt();
    let rms = r.rms_distance.unwrap();
    assert!((rms / expect - 1.0).abs() < 0.05, "rms {rms:e} vs {expect:e}");
    // Each index at most once.
    let mut c: Vec<usize> = r.pairs.iter().map(|p| p.0).collect();
    let mut d: Vec<usize> = r.pairs.iter().map(|p| p.1).collect();
    c.dedup();
    d.sort();
    d.dedup();
    assert_eq!((c.len(), d.len()), (r.pairs.len(), r.pairs.len()));
    // Without the transform nothing matches correctly.
    let r0 = match_grains(&s.ct, &s.dif, &RigidTransform::identity(), &match_params());
    assert_eq!(s.score(&r0).0, 0);
}

#[test]
fn fit_from_nearby_start_recovers_transform_within_noise_bound() {
    let truth = truth_90z_tilt();
    let s = scene(12, [16, 12, 8], &truth, SIGMA, SIGMA, 0.1);
    let nudge =
        RigidTransform::from_axis_angle_deg(Vec3::new(0.3, -1.0, 0.2), 1.5, Vec3::new(80e-6, -50e-6, 30e-6)).unwrap();
    let start = nudge.compose(&truth);
    let fit = fit_transform(&s.ct, &s.dif, &start, &FitParams::default()).unwrap();
    let sigma = SIGMA * 2f64.sqrt();
    let (rot_bound, trans_bound, rot_std) = noise_bounds(&s, sigma);
    let (rot_err, trans_err) = errors(&s, &fit.transform, &truth);
    assert!(rot_err <= rot_bound, "rotation error {rot_err:e}° > {rot_bound:e}°");
    assert!(trans_err <= trans_bound, "translation error {trans_err:e} m > {trans_bound:e} m");
    // The bound is tight enough to mean something: 30× below the 1.5° start error, and
    // translation at the 2 µm level (grains are 400 µm across).
    assert!(rot_bound < 0.05 && trans_bound < 2e-6, "{rot_bound}° {trans_bound:e} m");
    // The reported noise and standard error agree with the truth.
    assert!((fit.sigma / sigma - 1.0).abs() < 0.1, "σ̂ {:e} vs {sigma:e}", fit.sigma);
    assert!((fit.rotation_std_deg / rot_std - 1.0).abs() < 0.2, "{} vs {rot_std}", fit.rotation_std_deg);
    // Inliers: the common grains, less the few beyond 3.5 σ̂ (χ²₃ tail 0.7 %).
    let n = s.expected_pairs();
    assert!(fit.inliers <= n + 5 && fit.inliers as f64 >= 0.97 * n as f64, "{} of {n}", fit.inliers);
    // Matching with the fitted transform gives every pair, none wrong.
    let r = match_grains(&s.ct, &s.dif, &fit.transform, &match_params());
    assert_eq!(s.score(&r), (n, 0));
}

#[test]
fn global_fit_recovers_90_degree_frame_change_with_tilt() {
    let truth = truth_90z_tilt();
    let s = scene(13, [16, 12, 8], &truth, SIGMA, SIGMA, 0.1);
    let fit = fit_transform_global(&s.ct, &s.dif, &FitParams::default()).unwrap();
    let (rot_bound, trans_bound, _) = noise_bounds(&s, SIGMA * 2f64.sqrt());
    let (rot_err, trans_err) = errors(&s, &fit.transform, &truth);
    assert!(rot_err <= rot_bound && trans_err <= trans_bound, "{rot_err:e}° {trans_err:e} m");
    let r = match_grains(&s.ct, &s.dif, &fit.transform, &match_params());
    assert_eq!(s.score(&r), (s.expected_pairs(), 0));
}

#[test]
fn global_fit_recovers_arbitrary_rotation_of_anisotropic_sample() {
    // 37° about a skew axis is far from every axis-aligned rotation; the principal axes of the
    // 16 × 11 × 6 box find it.
    let truth =
        RigidTransform::from_axis_angle_deg(Vec3::new(1.0, 2.0, 3.0), 37.0, Vec3::new(-3e-3, 1e-3, 4e-3)).unwrap();
    let s = scene(14, [16, 11, 6], &truth, SIGMA, SIGMA, 0.1);
    let fit = fit_transform_global(&s.ct, &s.dif, &FitParams::default()).unwrap();
    let (rot_bound, trans_bound, _) = noise_bounds(&s, SIGMA * 2f64.sqrt());
    let (rot_err, trans_err) = errors(&s, &fit.transform, &truth);
    assert!(rot_err <= rot_bound && trans_err <= trans_bound, "{rot_err:e}° {trans_err:e} m");
    let r = match_grains(&s.ct, &s.dif, &fit.transform, &match_params());
    assert_eq!(s.score(&r), (s.expected_pairs(), 0));
}

#[test]
fn kabsch_is_exact_on_noise_free_data() {
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    let truth =
        RigidTransform::from_rotation_vector_deg(Vec3::new(40.0, -100.0, 25.0), Vec3::new(1e-3, 2e-3, -3e-3)).unwrap();
    for planar in [false, true] {
        let from: Vec<Vec3> = (0..50)
            .map(|_| {
                let z = if planar { 0.0 } else { rng.random_range(-1e-3..1e-3) };
                Vec3::new(rng.random_range(-1e-3..1e-3), rng.random_range(-1e-3..1e-3), z)
            })
            .collect();
        let to: Vec<Vec3> = from.iter().map(|p| truth.apply(p)).collect();
        let fit = kabsch(&from, &to).unwrap();
        assert!((fit.rotation - truth.rotation).amax() < 1e-12, "planar={planar}");
        // Translations are mm: 1e-12 relative.
        assert!((fit.translation - truth.translation).amax() < 1e-12 * 1e-3, "planar={planar}");
    }
}

#[test]
fn icp_is_exact_on_noise_free_data_with_missing_grains() {
    let truth = truth_90z_tilt();
    let s = scene(16, [10, 9, 8], &truth, 0.0, 0.0, 0.1);
    let nudge = RigidTransform::from_axis_angle_deg(Vec3::x(), 1.0, Vec3::new(50e-6, 0.0, 0.0)).unwrap();
    let fit = fit_transform(&s.ct, &s.dif, &nudge.compose(&truth), &FitParams::default()).unwrap();
    assert!((fit.transform.rotation - truth.rotation).amax() < 1e-12);
    assert!((fit.transform.translation - truth.translation).amax() < 1e-12 * 1e-2);
    assert_eq!(fit.inliers, s.expected_pairs());
    assert!(fit.residual_rms < 1e-15);
}

fn p(id: i64, x_um: f64, y_um: f64) -> MatchPoint {
    MatchPoint { id, position: Vec3::new(x_um, y_um, 0.0) * 1e-6, size: None }
}

#[test]
fn ambiguity_is_reported_for_a_constructed_case() {
    let id = RigidTransform::identity();
    // A diffraction grain at the origin with CT candidates at 10 µm and 12 µm: 12/10 < 1.5.
    let ct = [p(1, 10.0, 0.0), p(2, -12.0, 0.0)];
    let dif = [p(7, 0.0, 0.0)];
    let r = match_grains(&ct, &dif, &id, &match_params());
    assert_eq!(r.ambiguous.len(), 1);
    let a = &r.ambiguous[0];
    assert_eq!((a.side, a.index, a.candidates[0].0, a.candidates[1].0), (Side::Diffraction, 0, 0, 1));
    assert!((a.candidates[0].1 - 10e-6).abs() < 1e-18 && (a.candidates[1].1 - 12e-6).abs() < 1e-18);
    // Dropped by default: nothing paired.
    assert!(r.pairs.is_empty());
    assert_eq!((r.unmatched_ct.clone(), r.unmatched_dif.clone()), (vec![0, 1], vec![0]));
    assert_eq!(r.rms_distance, None);
    // Kept when asked: paired with the nearer.
    let keep = MatchParams { drop_ambiguous: false, ..match_params() };
    let r = match_grains(&ct, &dif, &id, &keep);
    assert_eq!(r.pairs.len(), 1);
    assert_eq!((r.pairs[0].0, r.pairs[0].1), (0, 0));
    assert_eq!(r.ambiguous.len(), 1);
    // Control: candidates at 10 and 40 µm are not ambiguous.
    let ct2 = [p(1, 10.0, 0.0), p(2, -40.0, 0.0)];
    let r = match_grains(&ct2, &dif, &id, &match_params());
    assert!(r.ambiguous.is_empty());
    assert_eq!(r.pairs.len(), 1);
    assert_eq!(r.unmatched_ct, vec![1]);
    // From the CT side: one CT grain, two diffraction grains at 10 and 12 µm (a split grain).
    let r = match_grains(&[p(1, 0.0, 0.0)], &[p(5, 10.0, 0.0), p(6, 0.0, 12.0)], &id, &match_params());
    assert_eq!(r.ambiguous.len(), 1);
    assert_eq!((r.ambiguous[0].side, r.ambiguous[0].index), (Side::Ct, 0));
    assert!(r.pairs.is_empty());
}

#[test]
fn size_test_resolves_a_positional_ambiguity() {
    let id = RigidTransform::identity();
    let mut ct = [p(1, 10.0, 0.0), p(2, -12.0, 0.0)];
    ct[0].size = Some(100e-6);
    ct[1].size = Some(200e-6);
    let mut dif = [p(7, 0.0, 0.0)];
    dif[0].size = Some(190e-6);
    let params = MatchParams { use_size: true, size_tolerance: 0.2, ..match_params() };
    let r = match_grains(&ct, &dif, &id, &params);
    assert!(r.ambiguous.is_empty());
    assert_eq!(r.size_rejected, 1);
    assert_eq!(r.pairs.len(), 1);
    assert_eq!((r.pairs[0].0, r.pairs[0].1), (1, 0));
}

#[test]
fn assignment_beats_mutual_nearest_in_a_chain() {
    // On a line, τ = 100 µm: A=0, a=30, B=55, b=90 µm. `a` is the nearest CT grain of both A
    // and B, and B is the nearest of `a`: mutual nearest neighbours would pair (a, B) only.
    // The optimal assignment pairs (a, A) and (b, B): cost (0.3² + 0.35²) < 0.25² + ½ + ½.
    let ct = [p(1, 30.0, 0.0), p(2, 90.0, 0.0)];
    let dif = [p(10, 0.0, 0.0), p(11, 55.0, 0.0)];
    let params = MatchParams { drop_ambiguous: false, ..match_params() };
    let r = match_grains(&ct, &dif, &RigidTransform::identity(), &params);
    let pairs: Vec<(usize, usize)> = r.pairs.iter().map(|x| (x.0, x.1)).collect();
    assert_eq!(pairs, vec![(0, 0), (1, 1)]);
    // B's candidates (25 and 35 µm) are within the ratio 1.5: reported.
    assert!(r.ambiguous.iter().any(|a| a.side == Side::Diffraction && a.index == 1));
    // A far-apart pair is not taken at the price of two close ones: A=0, a=0 µm, B=80 µm
    // (its partner missing), c=−80 µm (its partner missing) → (a, A) only.
    let ct = [p(1, 0.0, 0.0), p(2, -80.0, 0.0)];
    let dif = [p(10, 0.0, 0.0), p(11, 80.0, 0.0)];
    let r = match_grains(&ct, &dif, &RigidTransform::identity(), &params);
    let pairs: Vec<(usize, usize)> = r.pairs.iter().map(|x| (x.0, x.1)).collect();
    assert_eq!(pairs, vec![(0, 0)]);
    assert_eq!((r.unmatched_ct.clone(), r.unmatched_dif.clone()), (vec![1], vec![1]));
}

#[test]
fn greedy_fallback_for_huge_components_is_still_one_to_one() {
    let truth = RigidTransform::identity();
    let s = scene(17, [6, 6, 6], &truth, 0.0, 0.0, 0.0);
    // A tolerance of 3 spacings joins everything into one component.
    let params = MatchParams { tolerance: 3.0 * A, drop_ambiguous: false, max_component: 50, ..MatchParams::default() };
    let r = match_grains(&s.ct, &s.dif, &truth, &params);
    assert_eq!(r.greedy_components, 1);
    // Noise-free: greedy nearest-first takes every exact pair.
    assert_eq!(s.score(&r), (216, 0));
}

#[test]
fn errors_for_degenerate_and_too_small_input() {
    let line: Vec<Vec3> = (0..10).map(|i| Vec3::new(i as f64, 2.0 * i as f64, 0.5) * 1e-4).collect();
    assert!(matches!(kabsch(&line, &line), Err(MatchError::Degenerate(_))));
    let same = vec![Vec3::new(1.0, 1.0, 1.0); 5];
    assert!(matches!(kabsch(&same, &same), Err(MatchError::Degenerate(_))));
    let two = [Vec3::zeros(), Vec3::x()];
    assert!(matches!(kabsch(&two, &two), Err(MatchError::TooFewPoints { needed: 3, found: 2, .. })));
    let pts: Vec<MatchPoint> =
        line.iter().enumerate().map(|(i, &position)| MatchPoint { id: i as i64, position, size: None }).collect();
    let e = fit_transform(&pts, &pts, &RigidTransform::identity(), &FitParams::default()).unwrap_err();
    assert!(matches!(e, MatchError::Degenerate(_)), "{e}");
    assert!(e.to_string().contains("collinear"), "{e}");
    assert!(matches!(fit_transform_global(&pts, &pts, &FitParams::default()), Err(MatchError::Degenerate(_))));
    let few = &pts[..4];
    let e = fit_transform(few, few, &RigidTransform::identity(), &FitParams::default()).unwrap_err();
    assert!(matches!(e, MatchError::TooFewPoints { needed: 6, found: 4, .. }), "{e}");
    assert!(e.to_string().contains("need at least 6, found 4"), "{e}");
}

#[test]
fn not_converged_is_reported_with_last_estimate() {
    let truth = truth_90z_tilt();
    let s = scene(18, [10, 9, 8], &truth, SIGMA, SIGMA, 0.1);
    let nudge = RigidTransform::from_axis_angle_deg(Vec3::x(), 1.0, Vec3::zeros()).unwrap();
    let params = FitParams { max_iterations: 1, ..FitParams::default() };
    match fit_transform(&s.ct, &s.dif, &nudge.compose(&truth), &params) {
        Err(MatchError::NotConverged { iterations, transform, .. }) => {
            assert_eq!(iterations, 1);
            // The one step moved the estimate toward the truth.
            assert!(truth.angle_to_deg(&transform) < 1.0);
        }
        other => panic!("expected NotConverged, got {other:?}"),
    }
}

#[test]
fn rotation_matrix_checks() {
    let rz = Mat3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let t = RigidTransform::from_rotation_matrix(rz, Vec3::zeros()).unwrap();
    let v = RigidTransform::from_rotation_vector_deg(Vec3::new(0.0, 0.0, 90.0), Vec3::zeros()).unwrap();
    assert!((t.rotation - v.rotation).amax() < 1e-15);
    // Seven typed digits of a 30° rotation are accepted and made exactly orthonormal.
    let (c, s) = (0.8660254, 0.5);
    let typed = Mat3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
    let t = RigidTransform::from_rotation_matrix(typed, Vec3::zeros()).unwrap();
    assert!((t.rotation.transpose() * t.rotation - Mat3::identity()).amax() < 1e-15);
    assert!((t.rotation_angle_deg() - 30.0).abs() < 1e-5);
    // Not orthonormal.
    let e = RigidTransform::from_rotation_matrix(Mat3::new(1.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), Vec3::zeros())
        .unwrap_err();
    assert!(matches!(e, MatchError::InvalidRotation(_)) && e.to_string().contains("not orthonormal"), "{e}");
    // A reflection.
    let e = RigidTransform::from_rotation_matrix(Mat3::from_diagonal(&Vec3::new(1.0, 1.0, -1.0)), Vec3::zeros())
        .unwrap_err();
    assert!(e.to_string().contains("reflection"), "{e}");
    // Non-finite values and a zero axis.
    let mut nan = Mat3::identity();
    nan[(1, 2)] = f64::NAN;
    assert!(matches!(RigidTransform::from_rotation_matrix(nan, Vec3::zeros()), Err(MatchError::NonFinite(_))));
    assert!(matches!(
        RigidTransform::from_rotation_vector_deg(Vec3::new(f64::INFINITY, 0.0, 0.0), Vec3::zeros()),
        Err(MatchError::NonFinite(_))
    ));
    assert!(matches!(
        RigidTransform::from_axis_angle_deg(Vec3::zeros(), 5.0, Vec3::zeros()),
        Err(MatchError::InvalidRotation(_))
    ));
}

#[test]
fn transform_identities() {
    let t = truth_90z_tilt();
    let x = Vec3::new(1e-3, -2e-3, 0.7e-3);
    let back = t.inverse().apply(&t.apply(&x));
    assert!((back - x).amax() < 1e-18);
    let id = t.inverse().compose(&t);
    assert!((id.rotation - Mat3::identity()).amax() < 1e-15 && id.translation.amax() < 1e-18);
    assert_eq!(RigidTransform::identity().apply(&x), x);
    // The rotation vector round-trips.
    let rv = t.rotation_vector_deg();
    let t2 = RigidTransform::from_rotation_vector_deg(rv, t.translation).unwrap();
    assert!((t2.rotation - t.rotation).amax() < 1e-14);
    assert!((t.rotation_angle_deg() - rv.norm()).abs() < 1e-12);
    // Manifest form in µm round-trips.
    let back = t.to_spec(1e-6).to_transform(1e-6).unwrap();
    assert!((back.rotation - t.rotation).amax() < 1e-15 && (back.translation - t.translation).amax() < 1e-18);
    // Reports serialise the transform as rows and metres.
    let json = serde_json::to_value(t).unwrap();
    assert_eq!(json["translation_m"][0].as_f64().unwrap(), t.translation.x);
    assert_eq!(json["rotation"][0][1].as_f64().unwrap(), t.rotation[(0, 1)]);
}

#[derive(serde::Deserialize)]
struct Manifest {
    frame_transform: FrameTransformSpec,
}

fn parse(s: &str) -> Result<FrameTransformSpec, String> {
    toml::from_str::<Manifest>(s).map(|m| m.frame_transform).map_err(|e| e.to_string())
}

#[test]
fn manifest_forms_parse_and_convert_units() {
    assert_eq!(parse(r#"frame_transform = "fit""#).unwrap(), FrameTransformSpec::Fit { initial: None });
    let given =
        parse("frame_transform = { rotation = [[0, -1, 0], [1, 0, 0], [0, 0, 1]], translation = [10, 20, -5] }")
            .unwrap();
    let FrameTransformSpec::Given(spec) = &given else { panic!("{given:?}") };
    let t = spec.to_transform(1e-6).unwrap();
    assert!((t.rotation_angle_deg() - 90.0).abs() < 1e-12);
    assert!((t.translation - Vec3::new(10e-6, 20e-6, -5e-6)).amax() < 1e-20);
    let rv = parse("[frame_transform]\nrotation_vector_deg = [0, 0, 90]\ntranslation = [1, 2, 3]\n").unwrap();
    let FrameTransformSpec::Given(spec) = &rv else { panic!() };
    let t2 = spec.to_transform(1e-3).unwrap();
    assert!((t2.rotation - t.rotation).amax() < 1e-15);
    assert!((t2.translation - Vec3::new(1e-3, 2e-3, 3e-3)).amax() < 1e-18);
    // A fit with an initial guess.
    let f = parse("frame_transform = { fit = true, rotation_vector_deg = [0, 0, 90] }").unwrap();
    let FrameTransformSpec::Fit { initial: Some(init) } = &f else { panic!("{f:?}") };
    assert!(f.is_fit());
    assert!(init.to_transform_or_identity(1e-6).unwrap().translation == Vec3::zeros());
    assert!(init.to_transform(1e-6).unwrap_err().to_string().contains("missing `translation"));
    // Contradictory or incomplete tables.
    let both = parse("frame_transform = { rotation = [[1,0,0],[0,1,0],[0,0,1]], rotation_vector_deg = [0,0,1], translation = [0,0,0] }").unwrap();
    let FrameTransformSpec::Given(spec) = &both else { panic!() };
    assert!(spec.to_transform(1.0).unwrap_err().to_string().contains("not both"));
    let none = parse("frame_transform = { translation = [0,0,0] }").unwrap();
    let FrameTransformSpec::Given(spec) = &none else { panic!() };
    assert!(spec.to_transform(1.0).unwrap_err().to_string().contains("missing rotation"));
    let bad = parse("frame_transform = { rotation = [[1,0,0],[0,1,0],[0,0,-1]], translation = [0,0,0] }").unwrap();
    let FrameTransformSpec::Given(spec) = &bad else { panic!() };
    assert!(spec.to_transform(1.0).unwrap_err().to_string().contains("reflection"));
    // Parse errors name the line and what was expected.
    let e = parse("\nframe_transform = \"fot\"\n").unwrap_err();
    assert!(e.contains("line 2") && e.contains("expected \"fit\"") && e.contains("fot"), "{e}");
    let e = parse("frame_transform = { rotation_vector_deg = [0, 0], translation = [0,0,0] }").unwrap_err();
    assert!(e.contains("line 1"), "{e}");
    let e = parse("frame_transform = { rotaton = [0, 0, 1], translation = [0,0,0] }").unwrap_err();
    assert!(e.contains("rotaton"), "{e}");
}

#[test]
fn non_finite_positions_are_left_unmatched() {
    let mut ct = vec![p(1, 0.0, 0.0), p(2, 500.0, 0.0)];
    ct[1].position.x = f64::NAN;
    let mut dif = vec![p(3, 1.0, 0.0), p(4, 500.0, 0.0)];
    dif[1].position.y = f64::INFINITY;
    let r = match_grains(&ct, &dif, &RigidTransform::identity(), &match_params());
    assert_eq!(r.pairs.len(), 1);
    assert_eq!((r.unmatched_ct.clone(), r.unmatched_dif.clone()), (vec![1], vec![1]));
    // A tolerance that is not positive gives no pairs, not a panic.
    for tol in [0.0, -1.0, f64::NAN] {
        let r = match_grains(&ct, &dif, &RigidTransform::identity(), &MatchParams { tolerance: tol, ..match_params() });
        assert!(r.pairs.is_empty());
    }
}

#[test]
fn hundred_thousand_grains_match_and_fit() {
    let truth = truth_90z_tilt();
    let s = scene(19, [50, 50, 40], &truth, SIGMA, SIGMA, 0.1);
    assert!(s.ct.len() > 80_000);
    let t0 = std::time::Instant::now();
    let r = match_grains(&s.ct, &s.dif, &truth, &match_params());
    let t_match = t0.elapsed();
    assert_eq!(s.score(&r), (s.expected_pairs(), 0));
    let nudge = RigidTransform::from_axis_angle_deg(Vec3::y(), 0.2, Vec3::new(30e-6, 0.0, 0.0)).unwrap();
    let t0 = std::time::Instant::now();
    let fit = fit_transform(&s.ct, &s.dif, &nudge.compose(&truth), &FitParams::default()).unwrap();
    let t_fit = t0.elapsed();
    let (rot_bound, trans_bound, _) = noise_bounds(&s, SIGMA * 2f64.sqrt());
    let (rot_err, trans_err) = errors(&s, &fit.transform, &truth);
    assert!(rot_err <= rot_bound && trans_err <= trans_bound, "{rot_err:e}° {trans_err:e} m");
    eprintln!("100k: match {t_match:?}, fit {t_fit:?} ({} iterations)", fit.iterations);
    // O(N²) would take minutes here; a generous guard against it.
    assert!(t_match.as_secs_f64() < 20.0);
}

#[test]
fn fit_converges_on_many_small_noisy_sets() {
    // Small sets with large noise (σ√2 = 85 µm against a 300 µm minimum spacing) are where an
    // inlier at the threshold flips in and out between iterations, a cycle that never meets a
    // step tolerance (2 of these 200 seeds before cycle detection); the fit must still settle,
    // within the noise bound.
    let mut not_converged = 0;
    for seed in 0..200 {
        let truth = RigidTransform::from_rotation_vector_deg(
            Vec3::new(seed as f64, 90.0, -3.0 * seed as f64),
            Vec3::new(1e-3, 0.0, -(seed as f64) * 1e-4),
        )
        .unwrap();
        let s = scene(100 + seed, [8, 7, 5], &truth, 60e-6, 60e-6, 0.15);
        let nudge =
            RigidTransform::from_axis_angle_deg(Vec3::new(1.0, -1.0, 0.5), 2.0, Vec3::new(40e-6, 0.0, 20e-6)).unwrap();
        match fit_transform(&s.ct, &s.dif, &nudge.compose(&truth), &FitParams::default()) {
            Ok(fit) => {
                let (rot_bound, trans_bound, _) = noise_bounds(&s, 60e-6 * 2f64.sqrt());
                let (rot_err, trans_err) = errors(&s, &fit.transform, &truth);
                assert!(rot_err <= rot_bound && trans_err <= trans_bound, "seed {seed}: {rot_err:e}° {trans_err:e} m");
            }
            Err(MatchError::NotConverged { .. }) => not_converged += 1,
            Err(e) => panic!("seed {seed}: {e}"),
        }
    }
    assert_eq!(not_converged, 0);
}

#[test]
fn global_fit_on_a_cubic_sample_uses_the_axis_aligned_candidates() {
    // A cube of grains has no distinct principal axes, so only the 24 axis-aligned candidates
    // can start ICP near the truth: 90° about z with a 2° tilt.
    let truth = truth_90z_tilt();
    let s = scene(20, [11, 11, 11], &truth, SIGMA, SIGMA, 0.1);
    let fit = fit_transform_global(&s.ct, &s.dif, &FitParams::default()).unwrap();
    let (rot_bound, trans_bound, _) = noise_bounds(&s, SIGMA * 2f64.sqrt());
    let (rot_err, trans_err) = errors(&s, &fit.transform, &truth);
    assert!(rot_err <= rot_bound && trans_err <= trans_bound, "{rot_err:e}° {trans_err:e} m");
    // The candidates include the exact 90° about z.
    let rz = RigidTransform::from_axis_angle_deg(Vec3::z(), 90.0, Vec3::zeros()).unwrap();
    let g = initial_guesses(&s.ct, &s.dif).unwrap();
    assert_eq!(g.len(), 28);
    assert!(g.iter().any(|t| (t.rotation - rz.rotation).amax() < 1e-15));
}

#[test]
fn match_errors_locate_in_the_manifest() {
    let e = RigidTransform::from_rotation_matrix(Mat3::from_diagonal(&Vec3::new(1.0, -1.0, 1.0)), Vec3::zeros())
        .unwrap_err()
        .to_input_error("run.toml", Some(12), "frame_transform.rotation");
    assert_eq!(e.kind, grainforce::error::InputErrorKind::Physics);
    let text = e.to_string();
    assert!(text.starts_with("run.toml:12: column 'frame_transform.rotation': invalid rotation"), "{text}");
}

#[test]
fn global_fit_recovers_a_spin_about_the_normal_of_a_slab() {
    // A 20 × 20 × 6 slab turned 37° about its normal: the normal is a distinct principal axis,
    // the in-plane ones are not, and 37° is 8° from the nearest spin candidate (every 15°).
    let truth = RigidTransform::from_axis_angle_deg(Vec3::z(), 37.0, Vec3::new(0.5e-3, 2e-3, -1e-3)).unwrap();
    let s = scene(22, [20, 20, 6], &truth, SIGMA, SIGMA, 0.1);
    let fit = fit_transform_global(&s.ct, &s.dif, &FitParams::default()).unwrap();
    let (rot_bound, trans_bound, _) = noise_bounds(&s, SIGMA * 2f64.sqrt());
    let (rot_err, trans_err) = errors(&s, &fit.transform, &truth);
    assert!(rot_err <= rot_bound && trans_err <= trans_bound, "{rot_err:e}° {trans_err:e} m");
    let r = match_grains(&s.ct, &s.dif, &fit.transform, &match_params());
    assert_eq!(s.score(&r), (s.expected_pairs(), 0));
}

#[test]
fn fit_tolerates_a_third_of_grains_missing_from_each_set() {
    // 30 % missing of each kind: 30 % of the diffraction grains have no partner, well inside the
    // one-half breakdown of the median noise estimate.
    let truth = truth_90z_tilt();
    let s = scene(24, [14, 12, 8], &truth, SIGMA, SIGMA, 0.3);
    let nudge = RigidTransform::from_axis_angle_deg(Vec3::new(0.0, 1.0, 1.0), 1.0, Vec3::new(0.0, 60e-6, 0.0)).unwrap();
    let fit = fit_transform(&s.ct, &s.dif, &nudge.compose(&truth), &FitParams::default()).unwrap();
    let (rot_bound, trans_bound, _) = noise_bounds(&s, SIGMA * 2f64.sqrt());
    let (rot_err, trans_err) = errors(&s, &fit.transform, &truth);
    assert!(rot_err <= rot_bound && trans_err <= trans_bound, "{rot_err:e}° {trans_err:e} m");
    let r = match_grains(&s.ct, &s.dif, &fit.transform, &match_params());
    assert_eq!(s.score(&r), (s.expected_pairs(), 0));
    // The CT → diffraction lookup the assembler uses: a stress row only where a partner exists.
    let lookup = r.dif_of_ct(s.ct.len());
    assert_eq!(lookup.iter().filter(|x| x.is_some()).count(), s.expected_pairs());
    for (c, d) in lookup.iter().enumerate() {
        if let Some(d) = d {
            assert_eq!(s.ct_truth[c], s.dif_truth[*d]);
        }
    }
}

#[test]
fn match_params_read_from_toml_with_defaults() {
    let p: MatchParams = toml::from_str("tolerance = 2e-5\nuse_size = true").unwrap();
    assert_eq!(p.tolerance, 2e-5);
    assert!(p.use_size);
    assert_eq!(p.ambiguity_ratio, MatchParams::default().ambiguity_ratio);
    let e = toml::from_str::<MatchParams>("tolerence = 2e-5").unwrap_err().to_string();
    assert!(e.contains("tolerence"), "{e}");
    let f: FitParams = toml::from_str("max_iterations = 7").unwrap();
    assert_eq!(f.max_iterations, 7);
    assert_eq!(f.outlier_k, FitParams::default().outlier_k);
}
