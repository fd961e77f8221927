//! Phantom → solver, end to end.
//!
//! The ground-truth generator (`synth::generate`: a few hundred polydisperse spheres in a box
//! with smooth walls and an exactly admissible force network) is voxelised into a 16-bit label
//! TIFF (label = generator index + 1) at `R` voxels per mean radius, the box walls on the faces
//! of the imaged domain. `fabric::volume::extract_fabric` — what `grainforce fabric` runs — turns
//! it back into a fabric; its grains and contacts are matched to the generator's by label, and
//! the GEM least-squares system is solved for the forces, which must match the true ones.
//!
//! Voxelisation ([`phantom::voxelise_bridged`] with `bridge = 0.5`): a voxel belongs to the
//! sphere containing its centre with the smallest power `|x − c|² − R²`, and a voxel whose centre
//! lies within half a voxel of the surfaces of two spheres is solid too (the neck that partial
//! volume fills between touching grains in a real scan). The generator's spheres overlap by a
//! few % of a radius at their contacts (median 4 %: 0.3 voxel at R = 8), some only touch (its
//! contacts include gaps up to 10⁻³ of the radii), and a sphere touching another at a point
//! shares a voxel face with it only by chance of the grid: the neck makes every such contact a
//! disc of a few voxels. The interface stays on the radical plane (the common tangent plane of
//! touching spheres), so the points are not biased by it; the necks make the contact regions
//! larger and their centroids better (contact point RMS error 0.19–0.21 voxel against 0.26–0.27
//! without the neck; consistent-stress force error 0.045 against 0.069 RMS at R = 16), at the cost
//! of a small volume bias (volume RMS error 1.4 % against 0.4 % at R = 8). Pairs less than about
//! a voxel apart become contacts too, with a true force of zero (95 at R = 8, 53 at R = 16, for
//! 1179 true contacts). The box's walls map to the domain faces (`xmin` … `zmax`, the generator's
//! wall names), the voxel grid fitted to the box so that each face lies on a wall.
//!
//! Two sets of grain stresses are solved with (least squares, default weights, as `grainforce
//! run` does):
//! - **consistent**: Eq. 5 recomputed from the true forces at the *extracted* contact points and
//!   centroids, with the extracted volumes — what a perfect stress measurement on this fabric
//!   would give if the image were the truth. The stress rows are then satisfied exactly by the
//!   true forces; only the moment-balance rows are not (Σ (x̂_α − ĉ_p) × f_α ≠ 0 once the contact
//!   points x̂_α are off the true ones): the error is that of the contact points alone.
//! - **generator**: the generator's own stresses (true contact points, true spheres). The stress
//!   rows now also carry `(V̂_p / V_p − 1)` (the voxel volume error: the solver multiplies the
//!   measured σ̄_p by the extracted volume) and the contact point error in `Σ sym(f ⊗ x̂)`.
//!
//! Where the remaining error comes from:
//! - **Contact points.** The extracted point is the centroid of the shared voxel faces. It is off
//!   the generator's point by ≈ 0.2 voxel RMS (up to ~0.8) at every resolution: mostly in the
//!   contact plane (the staircase of a small tilted disc of a few tens of faces), plus, growing
//!   with the overlap in voxels, the generator's own convention (its point divides the centre
//!   line as `r_a : r_b`, the voxel interface lies on the radical plane, `(r_a − r_b) δ / (r_a +
//!   r_b)` apart for an overlap δ). Relative to the lever arm that is `O(1/R)`. The GEM system
//!   amplifies it: with the true contact points put back into the extracted fabric the forces
//!   are recovered to round-off (1e-14), so everything else (matching, walls, units, extra
//!   contacts) is exact. Random in-plane point errors of 0.2 voxel RMS on the generator's own
//!   fabric give an RMS force error of 0.08 (R = 8) and 0.04 (R = 16) mean forces; the
//!   phantom's errors are correlated and, at R = 8, meet 8 % extra (force-free) contacts, hence
//!   the larger error there.
//! - **Volumes** (generator stresses only). The voxel count matches the imaged body (the sphere
//!   minus its caps beyond radical planes and walls) to 1.4, 0.6, 0.3 % RMS at R = 8, 12, 16 (the
//!   filled necks add a bias of that order); but the generator divides its stresses by the full
//!   sphere volume, and its packing overlaps by ~4 % of a radius (up to 24 % at a wall), so
//!   `V̂/V` differs from 1 by ~0.9 % RMS at any resolution. Putting the generator's volumes and
//!   centroids into the fabric removes that part: RMS 0.11 → 0.07 at R = 16.
//! - **Centroids** hardly matter: with force balance `Σ_α s_pα f_α = 0` the centroid drops out of
//!   both the moment rows and the stress rows (`Σ s f ⊗ (x − c) = Σ s f ⊗ x`), so a centroid
//!   error enters only through the small force imbalance of the least-squares solution. The
//!   voxel centroid is within 0.12, 0.07, 0.05 voxel of the imaged body's.
//!
//! Normals play no part for grain–grain contacts (3 unknowns each); the walls are smooth and take
//! the declared wall normal, which is exact.
//!
//! Measured (300 grains, seed 3, size ratio 1.5; force error relative to the mean force, RMS /
//! max over contacts): consistent stresses 0.168 / 1.03 (R = 8), 0.079 / 0.39 (R = 12), 0.045 /
//! 0.20 (R = 16), 0.037 / 0.27 (R = 24), 0.018 / 0.07 (R = 32); the generator's stresses 0.24,
//! 0.13, 0.11, 0.11, 0.085 (RMS).
//!
//! `cargo test --test phantom_solve -- --nocapture` prints the errors; the larger variant
//! (`R = 24` and `32`) is `#[ignore]`d.

use std::collections::HashMap;
use std::path::Path;

use grainforce::assemble::{assemble, AssembleParams};
use grainforce::diagnostics::grain_stress_reconstructed;
use grainforce::fabric::volume::{extract_fabric, phantom, Face, VolumeFabric, VolumeParams, VolumePartner};
use grainforce::fabric::{Dim, Fabric, GrainStresses, Partner};
use grainforce::solve::{solve, SolveParams};
use grainforce::synth::{generate, SynthParams, Synthetic};
use grainforce::tensor::Vec3;

/// Half a voxel: the neck filled between touching spheres.
const BRIDGE: f64 = 0.5;

fn packing(n: usize, seed: u64) -> Synthetic {
    generate(&SynthParams { n_grains: n, seed, polydispersity: 1.5, ..SynthParams::default() }).unwrap()
}

/// What one voxel resolution gives.
#[derive(Debug)]
struct Outcome {
    r_vox: f64,
    shape: usize,
    /// Generator contacts with a non-zero force that the extraction did not find.
    missed: usize,
    /// Extracted contacts that are no generator contact (gaps under a voxel): true force 0.
    extra: usize,
    contacts: usize,
    /// Against the imaged bodies (spheres minus the caps beyond their radical planes and walls):
    /// max |ĉ − c| (voxels), max and RMS |V̂/V − 1|.
    centroid_max: f64,
    volume_max: f64,
    volume_rms: f64,
    /// The same against the generator's full spheres (what its stresses are divided by).
    gen_centroid_max: f64,
    gen_volume_rms: f64,
    /// Max and RMS over matched contacts of |x̂ − x| (voxels).
    point_max: f64,
    point_rms: f64,
    /// Force errors relative to the mean true force: (max, RMS) for each solve.
    /// Consistent stresses with the generator's contact points put into the extracted fabric.
    true_points: (f64, f64),
    consistent: (f64, f64),
    generator: (f64, f64),
    generator_exact_grains: (f64, f64),
}

/// Force errors of `forces` against `truth`, relative to the mean true force magnitude `mean`.
fn errors(forces: &[Vec3], truth: &[Vec3], mean: f64) -> (f64, f64) {
    let d: Vec<f64> = forces.iter().zip(truth).map(|(f, t)| (f - t).norm() / mean).collect();
    (d.iter().copied().fold(0.0, f64::max), (d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64).sqrt())
}

/// The generator's grain index of an extracted label.
fn index_of(label: i64) -> usize {
    label as usize - 1
}

fn solve_forces(fabric: &Fabric, stresses: &GrainStresses) -> Vec<Vec3> {
    let sys = assemble(fabric, stresses, &AssembleParams::default());
    solve(&sys, fabric, &SolveParams::default()).unwrap_or_else(|e| panic!("{e}")).forces
}

fn run(syn: &Synthetic, r_vox: f64, dir: &Path) -> Outcome {
    let gen = &syn.fabric;
    let radii: Vec<f64> = gen.grains.iter().map(|g| (3.0 * g.volume / (4.0 * std::f64::consts::PI)).cbrt()).collect();
    let mean_r = radii.iter().sum::<f64>() / radii.len() as f64;
    // A cubic grid fitted to the (cubic) box: voxel faces i = −½ and i = n − ½ on the walls.
    let len = syn.box_hi - syn.box_lo;
    let n = (len.x / (mean_r / r_vox)).round() as usize;
    let h = len.x / n as f64;
    for d in 0..3 {
        assert!((len[d] - len.x).abs() < 1e-9 * len.x, "the box is not cubic: {len:?}");
    }
    let spheres: Vec<phantom::Sphere> = gen
        .grains
        .iter()
        .zip(&radii)
        .enumerate()
        .map(|(i, (g, r))| phantom::Sphere { label: i as u32 + 1, centre: (g.centroid - syn.box_lo) / h - Vec3::repeat(0.5), radius: r / h })
        .collect();
    let path = dir.join(format!("phantom_r{r_vox}.tif"));
    phantom::write_tiff_u16_bridged(&path, &spheres, [n; 3], BRIDGE).unwrap();
    let mut p = VolumeParams::new(h);
    p.origin = syn.box_lo + Vec3::repeat(0.5 * h);
    p.domain_boundaries = Face::ALL.iter().map(|f| (*f, f.name().to_string())).collect();
    let vf: VolumeFabric = extract_fabric(&path, &p, &|_, _| {}).unwrap();
    assert_eq!(vf.grains.len(), gen.grains.len(), "every sphere is a grain");
    assert!(vf.grains.iter().all(|g| !g.cut()), "all six faces are walls");

    // The solver's fabric, with the generator's smooth walls (and their known totals).
    let fabric = vf.to_fabric(Dim::Three, gen.boundaries.clone()).unwrap();
    for (i, g) in fabric.grains.iter().enumerate() {
        assert_eq!(index_of(g.id.0), i, "grains in label order");
    }

    // Match contacts: (grain a, grain b or wall) → the generator's contact.
    #[derive(Hash, PartialEq, Eq)]
    enum Key {
        Grain(usize, usize),
        Wall(usize, String),
    }
    let key_gen = |c: &grainforce::fabric::Contact| match c.b {
        Partner::Grain(b) => Key::Grain(c.a, b),
        Partner::Boundary(w) => Key::Wall(c.a, gen.boundaries[w].name.clone()),
    };
    let by_key: HashMap<Key, usize> = gen.contacts.iter().enumerate().map(|(k, c)| (key_gen(c), k)).collect();
    let mut truth = Vec::with_capacity(fabric.contacts.len());
    let mut found = vec![false; gen.contacts.len()];
    let (mut extra, mut pts) = (0, Vec::new());
    let mut true_points = fabric.clone();
    for (vc, c) in vf.contacts.iter().zip(&fabric.contacts) {
        let a = index_of(vc.grain_a as i64);
        let key = match &vc.partner {
            VolumePartner::Grain(b) => Key::Grain(a, index_of(*b as i64)),
            VolumePartner::Boundary(name) => Key::Wall(a, name.clone()),
        };
        match by_key.get(&key) {
            Some(&k) => {
                found[k] = true;
                truth.push(syn.true_forces[k]);
                pts.push((c.point - gen.contacts[k].point).norm() / h);
                true_points.contacts[truth.len() - 1].point = gen.contacts[k].point;
            }
            None => {
                extra += 1;
                truth.push(Vec3::zeros());
            }
        }
    }
    let fmax = syn.true_forces.iter().map(|f| f.norm()).fold(0.0, f64::max);
    let missed = found.iter().zip(&syn.true_forces).filter(|(f, t)| !**f && t.norm() > 1e-9 * fmax).count();
    let mean_f = syn.true_forces.iter().map(|f| f.norm()).sum::<f64>() / syn.true_forces.len() as f64;

    // Grain geometry against the imaged bodies and against the generator's spheres.
    let bodies = imaged_bodies(&spheres, n);
    let rms = |v: &[f64]| (v.iter().map(|v| v * v).sum::<f64>() / v.len() as f64).sqrt();
    let centroid_max = fabric.grains.iter().zip(&bodies).map(|(a, b)| ((a.centroid - p.origin) / h - b.1).norm()).fold(0.0, f64::max);
    let vrel: Vec<f64> = fabric.grains.iter().zip(&bodies).map(|(a, b)| a.volume / (b.0 * h * h * h) - 1.0).collect();
    let volume_max = vrel.iter().map(|v| v.abs()).fold(0.0, f64::max);
    let volume_rms = rms(&vrel);
    let gen_centroid_max = fabric.grains.iter().zip(&gen.grains).map(|(a, b)| (a.centroid - b.centroid).norm() / h).fold(0.0, f64::max);
    let gen_vrel: Vec<f64> = fabric.grains.iter().zip(&gen.grains).map(|(a, b)| a.volume / b.volume - 1.0).collect();
    let gen_volume_rms = rms(&gen_vrel);
    let point_max = pts.iter().copied().fold(0.0, f64::max);
    let point_rms = rms(&pts);

    // 0. Consistent stresses on the extracted fabric with the true contact points: exact data,
    //    recovered to round-off (this checks the matching, the walls and the units).
    let st0 = GrainStresses::from_stresses(grain_stress_reconstructed(&true_points, &truth));
    let e0 = errors(&solve_forces(&true_points, &st0), &truth, mean_f);
    // 1. Stresses consistent with the extracted fabric (Eq. 5, true forces, extracted points).
    let consistent = GrainStresses::from_stresses(grain_stress_reconstructed(&fabric, &truth));
    let e1 = errors(&solve_forces(&fabric, &consistent), &truth, mean_f);
    // 2. The generator's stresses (true points, true volumes).
    let gen_stress = GrainStresses::from_stresses(syn.true_stress.clone());
    let e2 = errors(&solve_forces(&fabric, &gen_stress), &truth, mean_f);
    // 3. The same with the generator's centroids and volumes in the extracted fabric.
    let mut exact = fabric.clone();
    for (g, t) in exact.grains.iter_mut().zip(&gen.grains) {
        g.centroid = t.centroid;
        g.volume = t.volume;
    }
    let e3 = errors(&solve_forces(&exact, &gen_stress), &truth, mean_f);
    Outcome {
        r_vox,
        shape: n,
        missed,
        extra,
        contacts: fabric.contacts.len(),
        centroid_max,
        volume_max,
        volume_rms,
        gen_centroid_max,
        gen_volume_rms,
        point_max,
        point_rms,
        true_points: e0,
        consistent: e1,
        generator: e2,
        generator_exact_grains: e3,
    }
}

/// Volume (voxels³) and centroid (voxel units) of each imaged body: the sphere minus the caps
/// beyond its radical planes with the other spheres ([`phantom::truth`]) and beyond the walls
/// (the domain faces at `−½` and `n − ½`). The bridged necks (≲ 0.3 % of a grain) are left out.
fn imaged_bodies(spheres: &[phantom::Sphere], n: usize) -> Vec<(f64, Vec3)> {
    let (grains, _) = phantom::truth(spheres);
    grains
        .iter()
        .zip(spheres)
        .map(|(g, s)| {
            let (mut v, mut m) = (g.volume, g.centroid * g.volume);
            for d in 0..3 {
                for (wall, out) in [(-0.5, -1.0), (n as f64 - 0.5, 1.0)] {
                    // Cap of height t beyond the wall plane, centroid 3(2R − t)²/(4(3R − t)) from the centre.
                    let t = s.radius - (wall - s.centre[d]) * out;
                    if t > 0.0 {
                        let r = s.radius;
                        let vc = std::f64::consts::PI * t * t * (3.0 * r - t) / 3.0;
                        let mut cc = s.centre;
                        cc[d] += out * 3.0 * (2.0 * r - t).powi(2) / (4.0 * (3.0 * r - t));
                        v -= vc;
                        m -= cc * vc;
                    }
                }
            }
            (v, m / v)
        })
        .collect()
}

fn report(o: &Outcome, gen_contacts: usize) {
    println!(
        "R = {:>4} voxels ({}³): {} contacts extracted ({gen_contacts} generated, {} missed with force, {} extra with zero force); \
         grains vs imaged bodies: centroid max {:.3} vx, volume max {:.2} % (RMS {:.2} %); vs the generator's spheres: centroid max {:.3} vx, volume RMS {:.2} %; \
         contact points vs the generator's: max {:.3} vx, RMS {:.3} vx; \
         force error / mean force (max, RMS): true points {:.1e} {:.1e}; consistent stresses {:.4} {:.4}; generator stresses {:.4} {:.4}; same with the generator's centroids and volumes {:.4} {:.4}",
        o.r_vox,
        o.shape,
        o.contacts,
        o.missed,
        o.extra,
        o.centroid_max,
        100.0 * o.volume_max,
        100.0 * o.volume_rms,
        o.gen_centroid_max,
        100.0 * o.gen_volume_rms,
        o.point_max,
        o.point_rms,
        o.true_points.0,
        o.true_points.1,
        o.consistent.0,
        o.consistent.1,
        o.generator.0,
        o.generator.1,
        o.generator_exact_grains.0,
        o.generator_exact_grains.1
    );
}

/// Checks shared by both tests: contacts found, exact data recovered to round-off, geometry.
fn check_common(o: &Outcome, generated: usize) {
    let r = o.r_vox;
    assert_eq!(o.missed, 0, "R = {r}: contacts carrying force were not found");
    assert!(o.extra * 10 <= generated, "R = {r}: {} extra contacts of {generated}", o.extra);
    assert!(o.true_points.0 < 1e-9, "R = {r}: with the true contact points the data are exact, error {:e}", o.true_points.0);
    assert!(o.centroid_max < 0.2, "R = {r}: centroid error {} vx", o.centroid_max);
    assert!(o.point_rms < 0.3 && o.point_max < 1.0, "R = {r}: contact point error RMS {} max {} vx", o.point_rms, o.point_max);
}

#[test]
fn phantom_forces_are_recovered_and_improve_with_resolution() {
    let syn = packing(300, 3);
    let generated = syn.fabric.contacts.len();
    let dir = tempfile::tempdir().unwrap();
    let rs = [8.0, 12.0, 16.0];
    let out: Vec<Outcome> = rs.iter().map(|&r| run(&syn, r, dir.path())).collect();
    for o in &out {
        report(o, generated);
    }
    // Bounds (relative to the mean force; measured: RMS 0.17, 0.079, 0.045 and max 1.03, 0.39,
    // 0.20 for the consistent stresses; RMS 0.24, 0.13, 0.11 for the generator's).
    let consistent_rms = [0.25, 0.12, 0.07];
    let consistent_max = [1.5, 0.6, 0.35];
    let generator_rms = [0.35, 0.2, 0.16];
    let generator_exact_rms = [0.3, 0.15, 0.1];
    let volume_rms = [0.02, 0.01, 0.006];
    for (k, o) in out.iter().enumerate() {
        let r = o.r_vox;
        check_common(o, generated);
        assert!(o.consistent.1 < consistent_rms[k] && o.consistent.0 < consistent_max[k], "R = {r}: consistent stresses: error {:?}", o.consistent);
        assert!(o.generator.1 < generator_rms[k], "R = {r}: generator stresses: RMS error {}", o.generator.1);
        assert!(o.generator_exact_grains.1 < generator_exact_rms[k], "R = {r}: with exact grains: RMS error {}", o.generator_exact_grains.1);
        assert!(o.volume_rms < volume_rms[k], "R = {r}: volume error RMS {}", o.volume_rms);
    }
    // Finer voxels, smaller errors.
    for w in out.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        assert!(b.consistent.1 < a.consistent.1 && b.consistent.0 < a.consistent.0, "consistent: R {} → {}: {:?} → {:?}", a.r_vox, b.r_vox, a.consistent, b.consistent);
        assert!(b.generator.1 < a.generator.1, "generator: R {} → {}: {:?} → {:?}", a.r_vox, b.r_vox, a.generator, b.generator);
        assert!(b.generator_exact_grains.1 < a.generator_exact_grains.1, "exact grains: R {} → {}", a.r_vox, b.r_vox);
        assert!(b.volume_rms < a.volume_rms && b.centroid_max < a.centroid_max, "geometry: R {} → {}", a.r_vox, b.r_vox);
    }
    // The generator's stresses are divided by its full-sphere volumes: putting those volumes (and
    // centroids) back into the fabric removes the volume part of the error.
    let last = out.last().unwrap();
    assert!(last.generator_exact_grains.1 < last.generator.1, "the volume error does not show");
}

/// The same packing at 24 and 32 voxels per mean radius (303³ and 404³ voxels):
/// `cargo test --test phantom_solve finer -- --ignored --nocapture`.
#[test]
#[ignore]
fn phantom_forces_at_finer_resolutions() {
    let syn = packing(300, 3);
    let generated = syn.fabric.contacts.len();
    let dir = tempfile::tempdir().unwrap();
    let out: Vec<Outcome> = [16.0, 24.0, 32.0].iter().map(|&r| run(&syn, r, dir.path())).collect();
    for o in &out {
        report(o, generated);
        check_common(o, generated);
    }
    for w in out.windows(2) {
        assert!(w[1].consistent.1 < w[0].consistent.1, "R {} → {}: {:?} → {:?}", w[0].r_vox, w[1].r_vox, w[0].consistent, w[1].consistent);
    }
}
