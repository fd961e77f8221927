//! The paper's examples (Sect. 5), on equivalent fabrics built here.

use crate::common::*;
use grainforce::assemble::{assemble, AssembleParams};
use grainforce::diagnostics;
use grainforce::fabric::{Boundary, ContactId, ContactRecord, Dim, Fabric, FabricSources, Grain, GrainId, GrainStresses, PartnerRef};
use grainforce::solve::{solve, Backend, Method, SolveParams};
use grainforce::tensor::{Mat3, Vec3};

/// Example 5.2's geometry: a square array of `nx × ny` mono-disperse discs of diameter `d`
/// (thickness `t`) between smooth rigid walls, under the biaxial stress (sxx, syy), with the exact
/// frictionless forces. Contacts on `prescribed` walls carry their force as prescribed.
fn biaxial_array(nx: usize, ny: usize, d: f64, t: f64, sxx: f64, syy: f64, prescribed: &[&str]) -> (Fabric, Vec<Vec3>) {
    let r = d / 2.0;
    let id = |i: usize, j: usize| (i + nx * j) as i64 + 1;
    let mut grains = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            grains.push(Grain { id: GrainId(id(i, j)), centroid: Vec3::new(r + i as f64 * d, r + j as f64 * d, 0.0), volume: std::f64::consts::PI * r * r * t });
        }
    }
    let (fx, fy) = (sxx * d * t, syy * d * t); // compressive: negative
    let mut contacts = Vec::new();
    let mut truth = Vec::new();
    let mut add = |a: i64, b: PartnerRef, p: Vec3, n: Vec3, f: Vec3| {
        let wall = match &b {
            PartnerRef::Boundary(w) => prescribed.contains(&w.as_str()),
            _ => false,
        };
        contacts.push(ContactRecord {
            id: ContactId(contacts.len() as i64),
            grain_a: GrainId(a),
            grain_b: b,
            point: p,
            normal: Some(n),
            area: None,
            prescribed: if wall { [Some(f.x), Some(f.y), None] } else { [None; 3] },
            line: None,
        });
        truth.push(f);
    };
    for j in 0..ny {
        for i in 0..nx {
            let c = Vec3::new(r + i as f64 * d, r + j as f64 * d, 0.0);
            if i + 1 < nx {
                add(id(i, j), PartnerRef::Grain(GrainId(id(i + 1, j))), c + Vec3::new(r, 0.0, 0.0), Vec3::x(), Vec3::new(fx, 0.0, 0.0));
            }
            if j + 1 < ny {
                add(id(i, j), PartnerRef::Grain(GrainId(id(i, j + 1))), c + Vec3::new(0.0, r, 0.0), Vec3::y(), Vec3::new(0.0, fy, 0.0));
            }
            if i == 0 {
                add(id(i, j), PartnerRef::Boundary("left".into()), c - Vec3::new(r, 0.0, 0.0), -Vec3::x(), Vec3::new(-fx, 0.0, 0.0));
            }
            if i == nx - 1 {
                add(id(i, j), PartnerRef::Boundary("right".into()), c + Vec3::new(r, 0.0, 0.0), Vec3::x(), Vec3::new(fx, 0.0, 0.0));
            }
            if j == 0 {
                add(id(i, j), PartnerRef::Boundary("bottom".into()), c - Vec3::new(0.0, r, 0.0), -Vec3::y(), Vec3::new(0.0, -fy, 0.0));
            }
            if j == ny - 1 {
                add(id(i, j), PartnerRef::Boundary("top".into()), c + Vec3::new(0.0, r, 0.0), Vec3::y(), Vec3::new(0.0, fy, 0.0));
            }
        }
    }
    let wall = |name: &str, n: Vec3| Boundary { name: name.into(), normal: n, smooth: true, total_force: None, area: None };
    let boundaries = vec![wall("left", -Vec3::x()), wall("right", Vec3::x()), wall("bottom", -Vec3::y()), wall("top", Vec3::y())];
    (Fabric::new(Dim::Two, grains, contacts, boundaries, &FabricSources::generated()).unwrap(), truth)
}

#[test]
fn example_5_2_biaxial_discs() {
    let (d, t) = (1e-3, 1e-3);
    let (sxx, syy) = (-7.84e6, -4.15e6);
    let (nx, ny) = (8, 8);
    let (fabric, truth) = biaxial_array(nx, ny, d, t, sxx, syy, &["top", "left"]);
    // The grain stresses DEM would give: Eq. 5 of the exact forces.
    let stresses = GrainStresses::from_stresses(diagnostics::grain_stress_reconstructed(&fabric, &truth));
    let volume = (nx as f64 * d) * (ny as f64 * d) * t;
    assert!((diagnostics::assembly_volume(&fabric, Some(t)).unwrap() - volume).abs() < 1e-20);

    // ⟨σ⟩ by Eq. 11 is the imposed boundary stress, as in the paper.
    let (m, _) = diagnostics::macro_stress_measured(&fabric, &stresses, volume);
    let expect = Mat3::new(sxx, 0.0, 0.0, 0.0, syy, 0.0, 0.0, 0.0, 0.0);
    assert!((m - expect).amax() < 1e-6 * 7.84e6, "{m}");

    // GEM recovers the DEM forces ("practically identical") and ⟨σ⟩ from them (Eq. 12).
    let sys = assemble(&fabric, &stresses, &AssembleParams::default());
    for backend in [Backend::Qr, Backend::Normal, Backend::DenseSvd] {
        let sol = solve(&sys, &fabric, &SolveParams { backend, ..Default::default() }).unwrap();
        let err = max_rel_error(&sol.forces, &truth);
        assert!(err < 1e-10, "{backend:?}: {err}");
        let rec = diagnostics::macro_stress_reconstructed(&fabric, &sol.forces, volume);
        assert!((rec - expect).amax() < 1e-6 * 7.84e6, "{rec}");
    }
    // The frictionless conic solve agrees.
    let sol = solve(&sys, &fabric, &SolveParams { method: Method::Conic { friction: Some(0.0) }, ..Default::default() }).unwrap();
    assert!(max_rel_error(&sol.forces, &truth) < 1e-7);
}

#[test]
fn example_5_1_counting() {
    // 15 grains (3 columns × 5 rows), 33 contacts: 22 between grains, 3 on the bottom, 3 on each
    // side, 2 on the top whose forces are prescribed (η_g1 = η_g2 = {two contacts}); rough walls,
    // so 2 unknowns per active contact: 62 unknowns, 90 equations.
    let (nx, ny, d) = (3usize, 5usize, 1e-3);
    let id = |i: usize, j: usize| (i + nx * j) as i64 + 1;
    let mut grains = Vec::new();
    let mut contacts = Vec::new();
    for j in 0..ny {
        for i in 0..nx {
            grains.push(Grain { id: GrainId(id(i, j)), centroid: Vec3::new(i as f64 * d, j as f64 * d, 0.0), volume: 1e-9 });
        }
    }
    let mut add = |a: i64, b: PartnerRef, p: Vec3, pres: bool| {
        let n = contacts.len() as i64;
        contacts.push(ContactRecord { id: ContactId(n), grain_a: GrainId(a), grain_b: b, point: p, normal: None, area: None, prescribed: if pres { [Some(0.0), Some(-1.0), None] } else { [None; 3] }, line: None });
    };
    for j in 0..ny {
        for i in 0..nx {
            let c = Vec3::new(i as f64 * d, j as f64 * d, 0.0);
            if i + 1 < nx {
                add(id(i, j), PartnerRef::Grain(GrainId(id(i + 1, j))), c + Vec3::new(0.5 * d, 0.1 * d, 0.0), false);
            }
            if j + 1 < ny {
                add(id(i, j), PartnerRef::Grain(GrainId(id(i, j + 1))), c + Vec3::new(-0.1 * d, 0.5 * d, 0.0), false);
            }
        }
    }
    for i in 0..3 {
        add(id(i, 0), PartnerRef::Boundary("bottom".into()), Vec3::new(i as f64 * d, -0.5 * d, 0.0), false);
        add(id(0, i + 1), PartnerRef::Boundary("left".into()), Vec3::new(-0.5 * d, (i + 1) as f64 * d, 0.0), false);
        add(id(nx - 1, i + 1), PartnerRef::Boundary("right".into()), Vec3::new((nx as f64 - 0.5) * d, (i + 1) as f64 * d, 0.0), false);
    }
    add(id(0, ny - 1), PartnerRef::Boundary("top".into()), Vec3::new(0.0, (ny as f64 - 0.5) * d, 0.0), true);
    add(id(2, ny - 1), PartnerRef::Boundary("top".into()), Vec3::new(2.0 * d, (ny as f64 - 0.5) * d, 0.0), true);
    let rough = |name: &str, n: Vec3| Boundary { name: name.into(), normal: n, smooth: false, total_force: None, area: None };
    let boundaries = vec![rough("bottom", -Vec3::y()), rough("left", -Vec3::x()), rough("right", Vec3::x()), rough("top", Vec3::y())];
    let fabric = Fabric::new(Dim::Two, grains, contacts, boundaries, &FabricSources::generated()).unwrap();
    let stresses = GrainStresses::from_stresses(vec![grainforce::tensor::Stress::zero(); 15]);
    let c = assemble(&fabric, &stresses, &AssembleParams::default()).counts;
    assert_eq!((c.grains, c.contacts, c.prescribed), (15, 33, 4));
    assert_eq!(c.unknowns, 62);
    assert_eq!(c.equations, 90);
    assert!((c.contacts_per_grain() - 2.2).abs() < 1e-12);
    assert!(c.contacts_per_grain() < c.bound());
    assert!(c.determined_by_count());
}
