//! Fabric extraction from analytic phantoms whose grains and contacts are known exactly.

use grainforce::fabric::volume::phantom;
use grainforce::fabric::volume::source::LabelVolume;
use grainforce::fabric::volume::{extract_fabric_from_volume, Face, VolumeFabric, VolumeParams, VolumePartner};
use grainforce::tensor::Vec3;
use std::path::Path;

fn extract<T: grainforce::fabric::volume::source::Label>(vol: &LabelVolume<T>, p: &VolumeParams) -> VolumeFabric {
    extract_fabric_from_volume(vol, Path::new("phantom"), p, &|_, _| {}).unwrap()
}

fn angle_deg(a: &Vec3, b: &Vec3) -> f64 {
    a.normalize().dot(&b.normalize()).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Voxel size 1 and origin 0: positions are in voxel units.
fn unit() -> VolumeParams {
    VolumeParams::new(1.0)
}

struct Errors {
    normal: f64,
    iface_normal: f64,
    point: f64,
    /// Signed: (extracted − true) / true.
    area_rel: f64,
    volume_rel: f64,
    centroid: f64,
}

fn two_sphere_errors(r: f64, dir: Vec3, shift: Vec3) -> Errors {
    two_sphere_errors_with(r, dir, shift, &unit())
}

fn two_sphere_errors_with(r: f64, dir: Vec3, shift: Vec3, p: &VolumeParams) -> Errors {
    let n = (4.0 * r + 8.0) as usize;
    let s = phantom::two_spheres(n, r, 0.8 * r, 0.1 * r, dir, shift);
    let (tg, tc) = phantom::truth(&s);
    let vol = phantom::voxelise::<u16>(&s, [n, n, n]);
    let f = extract(&vol, p);
    assert_eq!(f.grains.len(), 2);
    assert_eq!(f.contacts.len(), 1, "{:?}", f.contacts);
    let c = &f.contacts[0];
    let t = &tc[0];
    assert_eq!((c.grain_a, c.partner.clone()), (1, VolumePartner::Grain(2)));
    let mut volume_rel: f64 = 0.0;
    let mut centroid: f64 = 0.0;
    for (g, t) in f.grains.iter().zip(&tg) {
        assert_eq!(g.label, t.label);
        volume_rel = volume_rel.max((g.volume - t.volume).abs() / t.volume);
        centroid = centroid.max((g.centroid - t.centroid).norm());
    }
    Errors {
        normal: angle_deg(&c.normal, &t.normal),
        iface_normal: angle_deg(&c.interface_normal, &t.normal),
        point: (c.point - t.point).norm(),
        area_rel: (c.area - t.area) / t.area,
        volume_rel,
        centroid,
    }
}

fn directions() -> Vec<Vec3> {
    vec![
        Vec3::new(1.0, 0.0, 0.0),
        Vec3::new(1.0, 1.0, 0.0),
        Vec3::new(1.0, 1.0, 1.0),
        Vec3::new(0.3, -0.5, 0.81),
        Vec3::new(-0.2, 0.9, 0.4),
        Vec3::new(0.7, 0.1, -0.7),
    ]
}

#[test]
fn two_spheres_errors_shrink_with_voxel_size() {
    // Radius of the larger sphere in voxels; shifts move the spheres off the voxel lattice.
    let shifts = [Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.31, 0.17, 0.43), Vec3::new(0.5, 0.5, 0.5)];
    let mut worst_by_r = Vec::new();
    for r in [6.0, 10.0, 16.0] {
        let mut w = [0.0f64; 6];
        let mut mean_n = 0.0;
        let mut mean_i = 0.0;
        let mut cnt = 0.0;
        let mut areas = Vec::new();
        for d in directions() {
            for sh in shifts {
                let e = two_sphere_errors(r, d, sh);
                for (k, v) in [e.normal, e.iface_normal, e.point, e.area_rel.abs(), e.volume_rel, e.centroid].into_iter().enumerate() {
                    w[k] = w[k].max(v);
                }
                mean_n += e.normal;
                mean_i += e.iface_normal;
                cnt += 1.0;
                areas.push((d, e.area_rel));
            }
        }
        let area_mean = areas.iter().map(|a| a.1).sum::<f64>() / cnt;
        // Faces of an axis parallel to the interface (a normal with a zero component) sit at one
        // sub-voxel offset only, so their share of the curvature ring is all or nothing: the
        // oblique interfaces average over offsets.
        let area_oblique = areas.iter().filter(|(d, _)| d.iter().all(|v| v.abs() > 0.05 * d.norm())).map(|a| a.1.abs()).fold(0.0, f64::max);
        println!(
            "R = {r:>4} voxels: max errors: normal {:.2}° (interface faces only {:.2}°; means {:.2}° vs {:.2}°), point {:.3} vx, area {:.1}% (mean {:+.1}%, oblique max {:.1}%), volume {:.2}%, centroid {:.3} vx",
            w[0], w[1], mean_n / cnt, mean_i / cnt, w[2], 100.0 * w[3], 100.0 * area_mean, 100.0 * area_oblique, 100.0 * w[4], w[5]
        );
        worst_by_r.push((r, w, mean_n / cnt, mean_i / cnt, area_mean, area_oblique));
    }
    // The bound: normal error under 3° at 10 voxels per radius.
    let at10 = worst_by_r[1].1;
    assert!(at10[0] < 3.0, "normal error {:.2}° at R = 10 voxels", at10[0]);
    assert!(at10[0] < 1.5, "normal error {:.2}° at R = 10 voxels: the ball estimate regressed", at10[0]);
    for (r, w, mn, mi, _, _) in &worst_by_r {
        // Voxel counting: volume within a few % even at 6 voxels per radius; centroid within
        // a fraction of a voxel; contact point within a voxel.
        assert!(w[4] < 0.05, "volume error {} at R = {r}", w[4]);
        assert!(w[5] < 0.25, "centroid error {} vx at R = {r}", w[5]);
        assert!(w[2] < 0.75, "contact point error {} vx at R = {r}", w[2]);
        // The ball estimate beats the interface faces on average.
        assert!(mn < mi, "R = {r}: ball normal mean {mn}° not better than interface {mi}°");
    }
    // Errors shrink as the voxels get smaller (R in voxels grows).
    assert!(worst_by_r[2].1[0] < worst_by_r[0].1[0], "normal error does not shrink");
    assert!(worst_by_r[2].1[4] < worst_by_r[0].1[4], "volume error does not shrink");
    // Area with the curvature ring removed: mean bias a few % (it was +47, +28, +19 % at R = 6,
    // 10, 16 without), oblique interfaces within 15 % at R = 16 (the scatter is the grid: a
    // disc of ~70 voxel faces); errors shrink with the voxel.
    let (m10, m16) = (worst_by_r[1].4, worst_by_r[2].4);
    assert!(m10.abs() < 0.12 && m16.abs() < 0.06, "area bias {m10} at R = 10, {m16} at R = 16");
    assert!(worst_by_r[2].5 < 0.15, "oblique area error {} at R = 16", worst_by_r[2].5);
    assert!(worst_by_r[2].5 < worst_by_r[0].5, "area error does not shrink");
    assert!(worst_by_r[2].1[3] < 0.4, "area error {}", worst_by_r[2].1[3]);
    // Without the correction the same spheres are biased high by the ring.
    let mut raw = unit();
    raw.area_curvature_correction = false;
    let biased: f64 = directions().iter().map(|d| two_sphere_errors_with(16.0, *d, shifts[1], &raw).area_rel).sum::<f64>() / 6.0;
    assert!(biased > 0.12, "uncorrected mean area error {biased} at R = 16");
}

#[test]
fn curvature_correction_makes_wall_contact_areas_unbiased() {
    // A sphere pushed through the xmin face (at i = −½) by t voxels: the exact contact is the
    // disc of radius² R² − (R − t)² on that plane.
    let mut p = unit();
    p.domain_boundaries = vec![(Face::XMin, "wall".into())];
    for r in [8.0, 16.0] {
        let mut errs = Vec::new();
        let mut raw_errs = Vec::new();
        for (t, (dy, dz)) in [(0.1, (0.0, 0.0)), (0.05, (0.3, 0.7)), (0.15, (0.5, 0.25)), (0.08, (0.9, 0.1)), (0.12, (0.61, 0.37))] {
            let t = t * r;
            let n = (2.0 * r + 6.0) as usize;
            let c = Vec3::new(r - t - 0.5, n as f64 / 2.0 + dy, n as f64 / 2.0 + dz);
            let s = [phantom::Sphere { label: 1, centre: c, radius: r }];
            let v = phantom::voxelise::<u16>(&s, [n, n, n]);
            let exact = std::f64::consts::PI * (r * r - (r - t) * (r - t));
            for (corr, out) in [(true, &mut errs), (false, &mut raw_errs)] {
                p.area_curvature_correction = corr;
                let f = extract(&v, &p);
                assert_eq!(f.contacts.len(), 1);
                out.push((f.contacts[0].area - exact) / exact);
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        println!("R = {r}: wall contact area error, corrected: mean {:+.3} (each {errs:.3?}); uncorrected: mean {:+.3}", mean(&errs), mean(&raw_errs));
        assert!(mean(&errs).abs() < 0.1, "R = {r}: corrected mean {}", mean(&errs));
        assert!(mean(&raw_errs) > 0.2, "R = {r}: uncorrected mean {}", mean(&raw_errs));
    }
}

#[test]
fn cubic_lattice_normals_and_counts_are_exact() {
    let m = 3;
    let r = 8.0;
    let s = phantom::cubic_lattice(m, r, 1.0, Vec3::repeat(r + 2.3));
    let n = (2.0 * (r + 2.3) + (m - 1) as f64 * (2.0 * r - 1.0) + 1.0) as usize;
    let (tg, tc) = phantom::truth(&s);
    let vol = phantom::voxelise::<u8>(&s, [n, n, n]);
    let f = extract(&vol, &unit());
    assert_eq!(f.grains.len(), 27);
    assert_eq!(tc.len(), 3 * m * m * (m - 1));
    assert_eq!(f.contacts.len(), tc.len());
    for (c, t) in f.contacts.iter().zip(&tc) {
        assert_eq!((c.grain_a, c.partner.clone()), (t.a, VolumePartner::Grain(t.b)));
        // The lattice is symmetric under reflection through each contact plane's normal axes up
        // to the offset 2.3 (not a multiple of 0.5), so the normals are within a small angle.
        assert!(angle_deg(&c.normal, &t.normal) < 1.5, "contact {}: normal {:?} vs {:?}", c.id, c.normal, t.normal);
        assert!((c.point - t.point).norm() < 0.6, "contact {}: point {:?} vs {:?}", c.id, c.point, t.point);
    }
    for (g, t) in f.grains.iter().zip(&tg) {
        assert!((g.volume - t.volume).abs() / t.volume < 0.03);
        assert!(!g.cut());
    }
}

#[test]
fn random_dense_packing_recovers_contacts_and_normals() {
    let r = 10.0;
    let n = 45;
    let l = 80.0;
    let s = phantom::random_packing(n, r, 0.15, l, 0.06, 7);
    let (tg, tc) = phantom::truth(&s);
    let vol = phantom::voxelise::<u16>(&s, [l as usize; 3]);
    let mut p = unit();
    p.min_area_voxels = 1;
    let f = extract(&vol, &p);
    assert_eq!(f.grains.len(), n);
    for (g, t) in f.grains.iter().zip(&tg) {
        assert!((g.volume - t.volume).abs() / t.volume < 0.04, "grain {}: {} vs {}", g.label, g.volume, t.volume);
        assert!((g.centroid - t.centroid).norm() < 0.3, "grain {} centroid", g.label);
    }
    // Contacts with a real overlap of at least 0.25 voxel must all be found.
    let mut errs = Vec::new();
    let mut missing = 0;
    for t in tc.iter().filter(|t| t.overlap > 0.25) {
        match f.contacts.iter().find(|c| c.grain_a == t.a && c.partner == VolumePartner::Grain(t.b)) {
            Some(c) => errs.push(angle_deg(&c.normal, &t.normal)),
            None => missing += 1,
        }
    }
    assert_eq!(missing, 0);
    assert!(errs.len() >= 40, "only {} contacts in the packing", errs.len());
    errs.sort_by(f64::total_cmp);
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let max = *errs.last().unwrap();
    println!("random packing, R = 10 voxels: {} contacts, normal error mean {mean:.2}°, median {:.2}°, max {max:.2}°", errs.len(), errs[errs.len() / 2]);
    assert!(mean < 1.0 && max < 3.0, "mean {mean}, max {max}");
    // Every extracted contact joins two grains whose spheres are within a voxel of touching.
    for c in &f.contacts {
        let VolumePartner::Grain(b) = c.partner else { panic!("no boundary declared") };
        let (sa, sb) = (&s[c.grain_a as usize - 1], &s[b as usize - 1]);
        assert!((sb.centre - sa.centre).norm() < sa.radius + sb.radius + 1.5, "spurious contact {}", c.id);
    }
}

/// A cuboid of labels `l` at voxels `[i0, i1) × [j0, j1) × [k0, k1)`.
fn paint(v: &mut LabelVolume<u32>, l: u32, i: (usize, usize), j: (usize, usize), k: (usize, usize)) {
    let [_, ny, nx] = v.shape;
    for kk in k.0..k.1 {
        for jj in j.0..j.1 {
            for ii in i.0..i.1 {
                v.data[(kk * ny + jj) * nx + ii] = l;
            }
        }
    }
}

#[test]
fn cuboids_give_exact_moments_area_and_normal() {
    let mut v = LabelVolume { shape: [12, 11, 20], data: vec![0u32; 12 * 11 * 20] };
    // Grain 7: 5×4×3 voxels at i 2..7, j 3..7, k 4..7; grain 9 beside it along +x, sharing 4×3 faces.
    paint(&mut v, 7, (2, 7), (3, 7), (4, 7));
    paint(&mut v, 9, (7, 10), (3, 7), (4, 7));
    let mut p = VolumeParams::new(2e-6);
    p.origin = Vec3::new(1e-3, -2e-3, 5e-4);
    // Flat faces in contact: no curvature ring to remove.
    p.area_curvature_correction = false;
    let f = extract(&v, &p);
    let h = 2e-6;
    let g = &f.grains[0];
    assert_eq!((g.label, g.voxels), (7, 60));
    assert!((g.volume - 60.0 * h * h * h).abs() < 1e-30);
    let c_expect = p.origin + Vec3::new(4.0, 4.5, 5.0) * h;
    assert!((g.centroid - c_expect).norm() < 1e-18, "{:?}", g.centroid);
    assert_eq!((g.bbox_min, g.bbox_max), ([2, 3, 4], [6, 6, 6]));
    // A box of a × b × c: M = diag(a², b², c²) V / 12.
    let vb = 60.0 * h.powi(3);
    let expect = [25.0, 16.0, 9.0].map(|s: f64| s * h * h * vb / 12.0);
    for (d, e) in expect.iter().enumerate() {
        assert!((g.second_moment[(d, d)] - e).abs() < 1e-12 * e, "M[{d}{d}] {} vs {e}", g.second_moment[(d, d)]);
    }
    assert!(g.second_moment[(0, 1)].abs() < 1e-40);
    let (ival, ivec) = g.principal_axes();
    // Smallest moment of inertia about the long (x) axis.
    assert!(ivec.column(0).x.abs() > 0.999999 && ival[0] < ival[1]);
    let c = &f.contacts[0];
    assert_eq!(c.faces, 12);
    assert!((c.area - 12.0 * h * h).abs() < 1e-24);
    assert!((c.point - (p.origin + Vec3::new(6.5, 4.5, 5.0) * h)).norm() < 1e-18, "{:?}", c.point);
    assert!((c.normal - Vec3::x()).norm() < 1e-12, "{:?}", c.normal);
    assert_eq!(c.interface_normal, Vec3::x());
    assert!(c.plane_fit < 1e-6);
}

#[test]
fn results_do_not_depend_on_slabs_or_threads() {
    let s = phantom::random_packing(20, 7.0, 0.2, 45.0, 0.06, 3);
    let vol = phantom::voxelise::<u16>(&s, [45, 45, 45]);
    let base = extract(&vol, &unit());
    for slab in [1, 3, 64] {
        for threads in [1, 2] {
            let mut p = unit();
            p.slab = slab;
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let f = pool.install(|| extract(&vol, &p));
            assert_eq!(f.grains, base.grains, "slab {slab}, {threads} threads");
            assert_eq!(f.contacts, base.contacts, "slab {slab}, {threads} threads");
        }
    }
}

#[test]
fn platens_domain_faces_and_cut_grains() {
    // z: label 1 is a platen slab at the top (k = 18..20); grains 5 (touching it), 6 (cut by
    // xmin), 8 (on the zmin face, declared a boundary).
    let mut v = LabelVolume { shape: [20, 16, 16], data: vec![0u32; 20 * 16 * 16] };
    paint(&mut v, 1, (0, 16), (0, 16), (18, 20));
    paint(&mut v, 5, (5, 9), (5, 9), (12, 18));
    paint(&mut v, 6, (0, 3), (2, 5), (6, 9));
    paint(&mut v, 8, (10, 13), (10, 13), (0, 2));
    let mut p = unit();
    p.platen_labels = vec![(1, "top".into())];
    p.domain_boundaries = vec![(Face::ZMin, "bottom".into())];
    let f = extract(&v, &p);
    let labels: Vec<u32> = f.grains.iter().map(|g| g.label).collect();
    assert_eq!(labels, vec![5, 6, 8], "the platen is not a grain");
    let g6 = f.grains.iter().find(|g| g.label == 6).unwrap();
    assert_eq!(g6.cut_faces, vec![Face::XMin]);
    assert!(!f.grains.iter().find(|g| g.label == 8).unwrap().cut(), "zmin is a declared boundary");
    assert_eq!(f.info.cut_grains, 1);
    let top = f.contacts.iter().find(|c| c.partner == VolumePartner::Boundary("top".into())).unwrap();
    assert_eq!((top.grain_a, top.faces), (5, 16));
    assert!((top.normal - Vec3::z()).norm() < 1e-9, "normal into the platen: {:?}", top.normal);
    assert!((top.point - Vec3::new(6.5, 6.5, 17.5)).norm() < 1e-12);
    let bot = f.contacts.iter().find(|c| c.partner == VolumePartner::Boundary("bottom".into())).unwrap();
    assert_eq!((bot.grain_a, bot.faces), (8, 9));
    assert_eq!(bot.normal, -Vec3::z());
    assert!((bot.point - Vec3::new(11.0, 11.0, -0.5)).norm() < 1e-12);
    assert_eq!(f.contacts.len(), 2);
    let ids: Vec<i64> = f.contacts.iter().map(|c| c.id.0).collect();
    assert_eq!(ids, vec![0, 1]);

    // Excluding cut grains.
    p.exclude_cut = true;
    let f2 = extract(&v, &p);
    assert_eq!(f2.grains.iter().map(|g| g.label).collect::<Vec<_>>(), vec![5, 8]);
    assert_eq!(f2.info.cut_grains_excluded, 1);

    // The boundaries implied, and the fabric for the solver.
    let b = f2.implied_boundaries();
    assert_eq!(b.len(), 2);
    assert!((b[0].normal - Vec3::z()).norm() < 1e-9 && b[1].normal == -Vec3::z());
    let fab = f2.to_fabric(grainforce::fabric::Dim::Three, b).unwrap();
    assert_eq!(fab.grains.len(), 2);
    assert_eq!(fab.contacts.len(), 2);
    // An undeclared boundary is an error naming the volume.
    let e = f2.to_fabric(grainforce::fabric::Dim::Three, vec![]).unwrap_err();
    assert!(e.to_string().contains("phantom") && e.to_string().contains("not declared"), "{e}");
}

#[test]
fn min_area_drops_small_contacts() {
    let mut v = LabelVolume { shape: [6, 6, 10], data: vec![0u32; 360] };
    paint(&mut v, 2, (1, 4), (1, 4), (1, 4));
    paint(&mut v, 3, (4, 6), (1, 3), (1, 2)); // shares 2 faces with grain 2
    let mut p = unit();
    assert_eq!(extract(&v, &p).contacts.len(), 1);
    p.min_area_voxels = 3;
    let f = extract(&v, &p);
    assert!(f.contacts.is_empty());
    assert_eq!(f.info.small_contacts_dropped, 1);
}

/// The study behind the default ball radius (`normal_ball` = 0.75 of the smaller grain's
/// equivalent radius): max and mean normal error on two spheres for several ball sizes. Run with
/// `cargo test --test volume_phantoms explore_ball -- --ignored --nocapture`. Larger balls are
/// better for spheres and less local for angular grains; the assertion keeps that trend honest.
#[test]
#[ignore]
fn explore_ball() {
    let shifts = [Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.31, 0.17, 0.43), Vec3::new(0.5, 0.5, 0.5)];
    for fac in [0.5, 0.75, 1.0, 1.25] {
        for r in [6.0, 10.0, 16.0] {
            let mut p = unit();
            p.normal_ball = fac;
            let mut w: f64 = 0.0;
            let mut m = 0.0;
            for d in directions() {
                for sh in shifts {
                    let e = two_sphere_errors_with(r, d, sh, &p);
                    w = w.max(e.normal);
                    m += e.normal / 18.0;
                }
            }
            println!("fac {fac} R {r}: max {w:.2} mean {m:.2}");
            if fac == 0.75 && r == 10.0 {
                assert!(w < 1.5, "default ball at R = 10: {w}°");
            }
        }
    }
}

#[test]
fn faces_parse_and_point_outward() {
    use std::str::FromStr;
    for f in Face::ALL {
        assert_eq!(Face::from_str(f.name()).unwrap(), f);
        let n = f.normal();
        assert_eq!(n.norm(), 1.0);
        // xmin points to −x, xmax to +x, …
        assert_eq!(n[f.index() / 2], if f.index() % 2 == 0 { -1.0 } else { 1.0 });
    }
    assert_eq!(Face::from_str(" ZMax ").unwrap(), Face::ZMax);
    assert!(Face::from_str("top").unwrap_err().contains("xmin"));
}

#[test]
fn phantom_truth_matches_closed_forms() {
    // Two equal spheres of radius 10 overlapping by 2: plane midway, disc radius² = 10² − 9².
    let s = phantom::two_spheres(40, 10.0, 10.0, 2.0, Vec3::x(), Vec3::zeros());
    let (g, c) = phantom::truth(&s);
    assert!((c[0].area - std::f64::consts::PI * 19.0).abs() < 1e-9);
    assert!((c[0].point - (s[0].centre + Vec3::x() * 9.0)).norm() < 1e-12);
    // Cap of height 1: V = π (3·10 − 1)/3.
    let v = 4.0 / 3.0 * std::f64::consts::PI * 1000.0 - std::f64::consts::PI * 29.0 / 3.0;
    assert!((g[0].volume - v).abs() < 1e-9);
    assert!(g[0].centroid.x < s[0].centre.x, "the cut side loses mass");
}

#[test]
fn bridged_voxelisation_joins_touching_spheres_on_their_tangent_plane() {
    let mut joined = 0;
    for (t, d) in directions().into_iter().enumerate() {
        // Touching spheres (overlap 0), off the grid.
        let s = phantom::two_spheres(40, 9.0, 6.0, 0.0, d, Vec3::new(0.13, 0.29, 0.41 + 0.05 * t as f64));
        let plain = phantom::voxelise::<u16>(&s, [40; 3]);
        // A lone sphere is not changed by the bridge: only voxels near two surfaces are added.
        let one = phantom::voxelise_bridged::<u16>(&s[..1], [40; 3], 0.5);
        assert_eq!(one.data, phantom::voxelise::<u16>(&s[..1], [40; 3]).data);
        assert_eq!(phantom::voxelise_bridged::<u16>(&s, [40; 3], 0.0).data, plain.data, "bridge 0 is the plain voxelisation");
        let v = phantom::voxelise_bridged::<u16>(&s, [40; 3], 0.5);
        // Every voxel of the plain phantom keeps its label; the added ones are near both surfaces.
        for (idx, (a, b)) in plain.data.iter().zip(&v.data).enumerate() {
            if *a != 0 {
                assert_eq!(a, b);
            } else if *b != 0 {
                joined += 1;
                let x = Vec3::new((idx % 40) as f64, ((idx / 40) % 40) as f64, (idx / 1600) as f64);
                for sp in &s {
                    assert!((x - sp.centre).norm() <= sp.radius + 0.5, "voxel {x:?} is not within half a voxel of sphere {}", sp.label);
                }
            }
        }
        let f = extract(&v, &unit());
        assert_eq!(f.contacts.len(), 1, "direction {d:?}: the touching spheres share faces");
        let c = &f.contacts[0];
        // The tangent point, where the radical plane touches both spheres.
        let tp = s[0].centre + (s[1].centre - s[0].centre).normalize() * 9.0;
        assert!((c.point - tp).norm() < 0.5, "direction {d:?}: contact point {:?}, tangent point {tp:?}", c.point);
        assert!(c.faces >= 8, "direction {d:?}: {} faces", c.faces);
    }
    assert!(joined > 0);
}

