use super::*;
use crate::fabric::Partner;

/// Largest force and moment imbalance over grains, relative to the largest contact force.
fn equilibrium_residual(s: &Synthetic) -> (f64, f64) {
    let fab = &s.fabric;
    let n = fab.grains.len();
    let mut fsum = vec![Vec3::zeros(); n];
    let mut msum = vec![Vec3::zeros(); n];
    for (c, f) in fab.contacts.iter().zip(&s.true_forces) {
        fsum[c.a] += f;
        msum[c.a] += (c.point - fab.grains[c.a].centroid).cross(f);
        if let Partner::Grain(b) = c.b {
            fsum[b] -= f;
            msum[b] -= (c.point - fab.grains[b].centroid).cross(f);
        }
    }
    let fmax = s.true_forces.iter().map(|f| f.norm()).fold(0.0, f64::max);
    let lmax = fab.grains.iter().map(|g| g.volume).fold(0.0, f64::max).cbrt();
    let rf = fsum.iter().map(|v| v.norm()).fold(0.0, f64::max) / fmax;
    let rm = msum.iter().map(|v| v.norm()).fold(0.0, f64::max) / (fmax * lmax);
    (rf, rm)
}

fn z_mean(s: &Synthetic) -> f64 {
    let z = s.fabric.contacts_per_grain();
    z.iter().sum::<usize>() as f64 / z.len() as f64
}

fn params(dim: Dim, n: usize, mu: f64) -> SynthParams {
    let stress = match dim {
        Dim::Two => Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, 0.0)),
        Dim::Three => Mat3::from_diagonal(&Vec3::new(-1e5, -1.6e5, -1.2e5)),
    };
    SynthParams { dim, n_grains: n, friction: mu, boundary_stress: stress, ..Default::default() }
}

/// fn and |ft| of every contact, from the fabric's normals.
fn normal_tangential(s: &Synthetic) -> Vec<(f64, f64)> {
    s.fabric
        .contacts
        .iter()
        .zip(&s.true_forces)
        .map(|(c, f)| {
            let n = s.fabric.normal(c).unwrap();
            let fnn = -f.dot(&n);
            (fnn, (f + n * fnn).norm())
        })
        .collect()
}

/// Every check an exact network must pass: equilibrium to round-off, compressive, inside the
/// cone of μ' = 0.8 μ (up to the projection's tiny correction), walls normal-only.
fn check_exact(s: &Synthetic, mu: f64) {
    let (rf, rm) = equilibrium_residual(s);
    assert!(rf < 1e-12 && rm < 1e-12, "force/moment imbalance {rf:e} / {rm:e}");
    let fmax = s.true_forces.iter().map(|f| f.norm()).fold(0.0, f64::max);
    assert!(fmax > 0.0);
    let mut n_loaded = 0;
    for ((fnn, ft), c) in normal_tangential(s).into_iter().zip(&s.fabric.contacts) {
        assert!(fnn >= 0.0, "contact {} pulls: fn = {fnn:e}", c.id);
        let is_wall = matches!(c.b, Partner::Boundary(_));
        if mu == 0.0 || is_wall {
            assert!(ft <= 1e-12 * fmax, "contact {}: ft = {ft:e} on a normal-only contact", c.id);
        } else {
            assert!(ft <= 0.8 * mu * fnn + 1e-9 * fmax, "contact {}: ft {ft:e} > 0.8 μ fn = {:e}", c.id, 0.8 * mu * fnn);
            assert!(ft <= mu * fnn, "contact {} outside the true cone", c.id);
        }
        if fnn > 1e-6 * fmax {
            n_loaded += 1;
        }
    }
    // Most contacts carry load (the network is not a few chains).
    assert!(n_loaded * 10 >= s.fabric.contacts.len() * 7, "{n_loaded} of {} contacts loaded", s.fabric.contacts.len());
}

/// Σ_p V_p σ̄_p (from the reported stresses) and Σ_boundary sym(f ⊗ x), absolute positions.
fn identity_sides(s: &Synthetic) -> (Mat3, Mat3) {
    let lhs = s.fabric.grains.iter().zip(&s.true_stress).fold(Mat3::zeros(), |m, (g, st)| m + st.0 * g.volume);
    let mut rhs = Mat3::zeros();
    for (c, f) in s.fabric.contacts.iter().zip(&s.true_forces) {
        if let Partner::Boundary(_) = c.b {
            rhs += f * c.point.transpose();
        }
    }
    (lhs, crate::tensor::sym(&rhs))
}

fn check_walls_and_identity(s: &Synthetic, sigma: &Mat3) {
    // Wall totals: σ · n · A, and the sum of the wall's contact forces.
    for (bi, b) in s.fabric.boundaries.iter().enumerate() {
        let want = sigma * b.normal * b.area.unwrap();
        let got = b.total_force.unwrap();
        assert!((got - want).norm() <= 1e-12 * want.norm(), "wall {}: total {got:?}, σ·n·A = {want:?}", b.name);
        let sum = s.fabric.contacts.iter().zip(&s.true_forces).filter(|(c, _)| c.b == Partner::Boundary(bi)).fold(Vec3::zeros(), |m, (_, f)| m + f);
        assert!((sum - got).norm() <= 1e-14 * want.norm());
    }
    let (lhs, rhs) = identity_sides(s);
    let scale = sigma.amax() * s.volume;
    assert!((lhs - rhs).amax() <= 1e-12 * scale, "Σ V σ̄ = {lhs:?} but Σ_boundary sym(f⊗x) = {rhs:?}");
    // With smooth walls the normal components are exact: Σ V σ̄_ii = σ_ii V_box.
    for i in 0..s.fabric.dim.n() {
        assert!((lhs[(i, i)] - sigma[(i, i)] * s.volume).abs() <= 1e-12 * scale, "component {i}: {} vs {}", lhs[(i, i)], sigma[(i, i)] * s.volume);
    }
}

/// Recomputes Eq. 5 from the fabric and the true forces, independently of the generator.
fn check_stresses(s: &Synthetic) {
    let fab = &s.fabric;
    let mut m = vec![Mat3::zeros(); fab.grains.len()];
    for (c, f) in fab.contacts.iter().zip(&s.true_forces) {
        m[c.a] += f * (c.point - fab.grains[c.a].centroid).transpose();
        if let Partner::Grain(b) = c.b {
            m[b] -= f * (c.point - fab.grains[b].centroid).transpose();
        }
    }
    let smax = s.true_stress.iter().map(|s| s.norm()).fold(0.0, f64::max);
    for (p, (mm, g)) in m.iter().zip(&fab.grains).enumerate() {
        let want = mm / g.volume;
        // The moment tensor is symmetric (moment balance), so Eq. 5 needs no symmetrisation.
        assert!((want - s.true_stress[p].0).amax() <= 1e-12 * smax);
        assert!((want - want.transpose()).amax() <= 1e-12 * smax);
    }
}

/// Geometry: ids, volumes, contact points and normals as documented.
fn check_geometry(s: &Synthetic, p: &SynthParams) {
    let fab = &s.fabric;
    for (i, g) in fab.grains.iter().enumerate() {
        assert_eq!(g.id.0, i as i64 + 1);
    }
    let radius = |g: usize| match p.dim {
        Dim::Three => (fab.grains[g].volume * 3.0 / (4.0 * std::f64::consts::PI)).cbrt(),
        Dim::Two => (fab.grains[g].volume / (std::f64::consts::PI * p.thickness)).sqrt(),
    };
    let rmin = 2.0 * p.mean_radius / (1.0 + p.polydispersity);
    for (k, c) in fab.contacts.iter().enumerate() {
        assert_eq!(c.id.0, k as i64);
        let n = c.normal.unwrap();
        assert!((n.norm() - 1.0).abs() < 1e-14);
        let ca = fab.grains[c.a].centroid;
        match c.b {
            Partner::Grain(b) => {
                let d = fab.grains[b].centroid - ca;
                assert!((d.normalize() - n).norm() < 1e-14);
                let (ra, rb) = (radius(c.a), radius(b));
                assert!(ra >= rmin * (1.0 - 1e-12) && rb >= rmin * (1.0 - 1e-12));
                assert!(d.norm() < (ra + rb) * (1.0 + p.gap_tol) * (1.0 + 1e-12));
                // Small overlaps: the packing is relaxed.
                assert!(d.norm() > (ra + rb) * 0.9, "overlap of {} radii", 1.0 - d.norm() / (ra + rb));
                assert!((c.point - (ca + d * (ra / (ra + rb)))).norm() < 1e-12 * d.norm());
            }
            Partner::Boundary(bi) => {
                let b = &fab.boundaries[bi];
                assert_eq!(n, b.normal);
                let axis = b.normal.iamax();
                let plane = if b.normal[axis] > 0.0 { s.box_hi[axis] } else { s.box_lo[axis] };
                assert_eq!(c.point[axis], plane);
            }
        }
        if p.dim == Dim::Two {
            assert_eq!(c.point.z, 0.0);
            assert_eq!(s.true_forces[k].z, 0.0);
        }
    }
    let names: Vec<&str> = fab.boundaries.iter().map(|b| b.name.as_str()).collect();
    match p.dim {
        Dim::Two => assert_eq!(names, ["xmin", "xmax", "ymin", "ymax"]),
        Dim::Three => assert_eq!(names, ["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"]),
    }
    let l = s.box_hi - s.box_lo;
    let v = if p.dim == Dim::Two { l.x * l.y * p.thickness } else { l.x * l.y * l.z };
    assert!((s.volume - v).abs() <= 1e-15 * v);
}

fn check_all(dim: Dim, n: usize, mu: f64) -> Synthetic {
    let p = params(dim, n, mu);
    let s = generate(&p).unwrap();
    check_geometry(&s, &p);
    check_exact(&s, mu);
    check_walls_and_identity(&s, &p.boundary_stress);
    check_stresses(&s);
    assert_eq!(s.stresses.stress.iter().map(|x| x.unwrap()).collect::<Vec<_>>(), s.true_stress);
    assert!(s.stresses.std.iter().all(Option::is_none));
    assert!(s.corrupted.is_empty());
    s
}

#[test]
fn exact_3d_frictional() {
    check_all(Dim::Three, 300, 0.5);
}

#[test]
fn exact_3d_frictionless() {
    check_all(Dim::Three, 300, 0.0);
}

#[test]
fn exact_2d_frictional() {
    check_all(Dim::Two, 300, 0.3);
}

#[test]
fn exact_2d_frictionless() {
    check_all(Dim::Two, 300, 0.0);
}

#[test]
fn ten_grains() {
    for dim in [Dim::Two, Dim::Three] {
        for mu in [0.0, 0.5] {
            for seed in 1..4 {
                let p = SynthParams { seed, ..params(dim, 10, mu) };
                match generate(&p) {
                    Ok(s) => {
                        check_exact(&s, mu);
                        check_walls_and_identity(&s, &p.boundary_stress);
                    }
                    Err(e) => panic!("{dim:?} μ = {mu} seed {seed}: {e}"),
                }
            }
        }
    }
}

#[test]
fn equilibrium_only_balances_every_grain() {
    for dim in [Dim::Two, Dim::Three] {
        let p = SynthParams { admissibility: Admissibility::EquilibriumOnly, ..params(dim, 300, 0.5) };
        let s = generate(&p).unwrap();
        let (rf, rm) = equilibrium_residual(&s);
        assert!(rf < 1e-12 && rm < 1e-12, "{rf:e} {rm:e}");
        check_walls_and_identity(&s, &p.boundary_stress);
        check_stresses(&s);
        // The guess is the mean-field traction: most contacts stay compressive.
        let nt = normal_tangential(&s);
        let comp = nt.iter().filter(|(f, _)| *f > 0.0).count();
        assert!(comp * 10 > nt.len() * 7, "{comp} of {} compressive", nt.len());
    }
}

/// The solver's system (METHOD.md: 12 rows per grain in 3D, 6 in 2D; 3 (2) unknowns per
/// grain–grain contact, 1 per smooth-wall contact) has full column rank and its dense
/// least-squares solution is the true network: what the solver's recovery tests rely on.
fn recover_dense(s: &Synthetic) -> f64 {
    let fab = &s.fabric;
    let nd = fab.dim.n();
    let rpg = nd * (nd + 1);
    let mut cols: Vec<(usize, Vec3)> = Vec::new();
    for (ci, c) in fab.contacts.iter().enumerate() {
        match c.b {
            Partner::Grain(_) => (0..nd).for_each(|k| {
                let mut e = Vec3::zeros();
                e[k] = 1.0;
                cols.push((ci, e))
            }),
            Partner::Boundary(bi) => cols.push((ci, fab.boundaries[bi].normal)),
        }
    }
    let l0 = fab.length_scale();
    let f0 = s.true_forces.iter().map(|f| f.norm()).fold(0.0, f64::max);
    let mut k = nalgebra::DMatrix::<f64>::zeros(rpg * fab.grains.len(), cols.len());
    let mut b = nalgebra::DVector::<f64>::zeros(rpg * fab.grains.len());
    let put = |k: &mut nalgebra::DMatrix<f64>, g: usize, j: usize, sgn: f64, l: Vec3, e: Vec3| {
        let r = g * rpg;
        let l = l / l0;
        for i in 0..nd {
            k[(r + i, j)] += sgn * e[i];
        }
        let m = l.cross(&e);
        let st = e * l.transpose();
        let st = (st + st.transpose()) * 0.5;
        if nd == 3 {
            for i in 0..3 {
                k[(r + 3 + i, j)] += sgn * m[i];
            }
            for (q, &(a, bb)) in crate::tensor::VOIGT.iter().enumerate() {
                k[(r + 6 + q, j)] += sgn * st[(a, bb)];
            }
        } else {
            k[(r + 2, j)] += sgn * m.z;
            for (q, &(a, bb)) in crate::tensor::VOIGT_2D.iter().enumerate() {
                k[(r + 3 + q, j)] += sgn * st[(a, bb)];
            }
        }
    };
    for (j, (ci, e)) in cols.iter().enumerate() {
        let c = &fab.contacts[*ci];
        put(&mut k, c.a, j, 1.0, c.point - fab.grains[c.a].centroid, *e);
        if let Partner::Grain(g) = c.b {
            put(&mut k, g, j, -1.0, c.point - fab.grains[g].centroid, *e);
        }
    }
    for (p, g) in fab.grains.iter().enumerate() {
        let v = s.true_stress[p].0 * g.volume / (f0 * l0);
        let r = p * rpg + nd + if nd == 3 { 3 } else { 1 };
        let comps: &[(usize, usize)] = if nd == 3 { &crate::tensor::VOIGT } else { &crate::tensor::VOIGT_2D };
        for (q, &(a, bb)) in comps.iter().enumerate() {
            b[r + q] = v[(a, bb)];
        }
    }
    let svd = k.clone().svd(true, true);
    let smin = svd.singular_values.min();
    let smax = svd.singular_values.max();
    assert!(smin > 1e-8 * smax, "K is rank deficient: σ_min/σ_max = {:e}", smin / smax);
    let x = svd.solve(&b, 1e-14 * smax).unwrap();
    let mut err: f64 = 0.0;
    for (j, (ci, e)) in cols.iter().enumerate() {
        err = err.max((x[j] - s.true_forces[*ci].dot(e) / f0).abs());
    }
    err
}

#[test]
fn true_forces_are_the_unique_solution_of_the_gem_system() {
    for (dim, mu) in [(Dim::Three, 0.5), (Dim::Three, 0.0), (Dim::Two, 0.5), (Dim::Two, 0.0)] {
        let s = generate(&params(dim, 60, mu)).unwrap();
        let err = recover_dense(&s);
        assert!(err < 1e-9, "{dim:?} μ = {mu}: recovery error {err:e} (relative to the largest force)");
    }
}

#[test]
fn deterministic_from_the_seed() {
    let p = params(Dim::Three, 150, 0.5);
    let p = SynthParams { noise: Some(Noise { std: NoiseStd::Relative(0.05) }), corrupt: Some(Corruption { grains: CorruptCount::Count(5), mode: CorruptionMode::Rotate { angle: 0.3 } }), ..p };
    let a = generate(&p).unwrap();
    // The same seed on one thread: identical to the bit.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let b = pool.install(|| generate(&p).unwrap());
    assert_eq!(a.fabric, b.fabric);
    assert_eq!(a.true_forces, b.true_forces);
    assert_eq!(a.true_stress, b.true_stress);
    assert_eq!(a.stresses, b.stresses);
    assert_eq!(a.corrupted, b.corrupted);
    let c = generate(&SynthParams { seed: p.seed + 1, ..p.clone() }).unwrap();
    assert_ne!(a.fabric.grains[0].centroid, c.fabric.grains[0].centroid);
    assert_ne!(a.corrupted, c.corrupted);
}

#[test]
fn coordination_in_target_range() {
    let s = generate(&SynthParams { admissibility: Admissibility::EquilibriumOnly, ..params(Dim::Three, 2000, 0.5) }).unwrap();
    let z = z_mean(&s);
    assert!((5.0..=7.5).contains(&z), "3D Z = {z}");
    let s = generate(&SynthParams { admissibility: Admissibility::EquilibriumOnly, ..params(Dim::Two, 2000, 0.5) }).unwrap();
    let z = z_mean(&s);
    assert!((3.5..=5.0).contains(&z), "2D Z = {z}");
}

/// Sample mean and standard deviation of the noise added to every independent component.
fn noise_stats(s: &Synthetic) -> (f64, f64, usize) {
    let comps: &[(usize, usize)] = if s.fabric.dim == Dim::Two { &crate::tensor::VOIGT_2D } else { &crate::tensor::VOIGT };
    let mut e = Vec::new();
    for (m, t) in s.stresses.stress.iter().zip(&s.true_stress) {
        let m = m.unwrap();
        assert_eq!(m.0, m.0.transpose());
        for &(i, j) in comps {
            e.push(m.0[(i, j)] - t.0[(i, j)]);
        }
        if s.fabric.dim == Dim::Two {
            assert_eq!(m.0[(2, 2)], 0.0);
        }
    }
    let n = e.len() as f64;
    let mean = e.iter().sum::<f64>() / n;
    let var = e.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt(), e.len())
}

#[test]
fn noise_has_the_requested_std() {
    for dim in [Dim::Two, Dim::Three] {
        let sd = 2.5e3;
        let p = SynthParams { noise: Some(Noise { std: NoiseStd::Absolute(sd) }), admissibility: Admissibility::EquilibriumOnly, ..params(dim, 400, 0.5) };
        let s = generate(&p).unwrap();
        let (mean, std, n) = noise_stats(&s);
        // Standard errors: s/√n for the mean, s/√(2n) for the standard deviation; 5 of them.
        let nf = n as f64;
        assert!(mean.abs() < 5.0 * sd / nf.sqrt(), "mean {mean}");
        assert!((std - sd).abs() < 5.0 * sd / (2.0 * nf).sqrt(), "std {std} vs {sd} ({n} samples)");
        assert!(s.stresses.std.iter().all(|v| *v == Some(sd)));
        // Relative: a fraction of the mean grain stress norm.
        let p = SynthParams { noise: Some(Noise { std: NoiseStd::Relative(0.1) }), ..p };
        let s = generate(&p).unwrap();
        let norms: Vec<f64> = s.true_stress.iter().map(|t| t.norm()).filter(|v| *v > 0.0).collect();
        let want = 0.1 * norms.iter().sum::<f64>() / norms.len() as f64;
        let (_, std, _) = noise_stats(&s);
        assert!((std - want).abs() < 5.0 * want / (2.0 * nf).sqrt(), "relative: std {std} vs {want}");
        assert_eq!(s.stresses.std[0], Some(want));
    }
}

#[test]
fn corruption_modes() {
    let base = SynthParams { admissibility: Admissibility::EquilibriumOnly, ..params(Dim::Three, 200, 0.5) };
    let modes = [
        CorruptionMode::Additive { error: 1e4 },
        CorruptionMode::Scale { factor: 3.0 },
        CorruptionMode::Rotate { angle: 0.7 },
        CorruptionMode::Swap,
    ];
    for mode in modes {
        let p = SynthParams { corrupt: Some(Corruption { grains: CorruptCount::Count(7), mode }), ..base.clone() };
        let s = generate(&p).unwrap();
        let want = if mode == CorruptionMode::Swap { 8 } else { 7 };
        assert_eq!(s.corrupted.len(), want, "{mode:?}");
        assert!(s.corrupted.windows(2).all(|w| w[0] < w[1]));
        for (g, (m, t)) in s.stresses.stress.iter().zip(&s.true_stress).enumerate() {
            let m = m.unwrap().0;
            let t = t.0;
            if !s.corrupted.contains(&g) {
                assert_eq!(m, t, "grain {g} changed but is not listed");
                continue;
            }
            assert_ne!(m, t, "{mode:?}: grain {g} listed but unchanged");
            match mode {
                CorruptionMode::Additive { error } => {
                    for &(i, j) in &crate::tensor::VOIGT {
                        assert!(((m[(i, j)] - t[(i, j)]).abs() - error).abs() < 1e-9 * error);
                    }
                }
                CorruptionMode::Scale { factor } => assert!((m - t * factor).amax() <= 1e-12 * t.amax()),
                CorruptionMode::Rotate { .. } => {
                    // Same invariants, different tensor.
                    let (a, _) = Stress(m).principal();
                    let (b, _) = Stress(t).principal();
                    for k in 0..3 {
                        assert!((a[k] - b[k]).abs() <= 1e-9 * t.amax());
                    }
                    assert!((m - t).amax() > 1e-3 * t.amax());
                }
                CorruptionMode::Swap => {
                    let partner = s.corrupted.iter().find(|&&h| h != g && s.true_stress[h].0 == m);
                    assert!(partner.is_some(), "grain {g} does not hold another listed grain's tensor");
                }
            }
        }
    }
    // A fraction, and too many.
    let p = SynthParams { corrupt: Some(Corruption { grains: CorruptCount::Fraction(0.05), mode: CorruptionMode::Scale { factor: 2.0 } }), ..base.clone() };
    assert_eq!(generate(&p).unwrap().corrupted.len(), 10);
    let p = SynthParams { corrupt: Some(Corruption { grains: CorruptCount::Count(1000), mode: CorruptionMode::Swap }), ..base };
    assert!(matches!(generate(&p), Err(SynthError::Param { name: "corrupt", .. })));
}

#[test]
fn bad_parameters_are_reported() {
    let ok = params(Dim::Three, 50, 0.5);
    let cases: Vec<(SynthParams, &str)> = vec![
        (SynthParams { n_grains: 1, ..ok.clone() }, "n_grains"),
        (SynthParams { polydispersity: 0.5, ..ok.clone() }, "polydispersity"),
        (SynthParams { mean_radius: -1.0, ..ok.clone() }, "mean_radius"),
        (SynthParams { friction: f64::NAN, ..ok.clone() }, "friction"),
        (SynthParams { boundary_stress: Mat3::from_diagonal(&Vec3::new(-1e5, 1e5, -1e5)), ..ok.clone() }, "boundary_stress"),
        (SynthParams { boundary_stress: crate::tensor::sym_from_voigt([-1e5, -1e5, -1e5, 0.0, 0.0, 2e4]), ..ok.clone() }, "boundary_stress"),
        (SynthParams { boundary_stress: Mat3::from_diagonal(&Vec3::new(-1e5, 0.0, -1e5)), ..params(Dim::Two, 50, 0.5) }, "boundary_stress"),
        (SynthParams { packing_fraction: Some(1.2), ..ok.clone() }, "packing_fraction"),
        (SynthParams { cone_margin: 0.0, ..ok.clone() }, "cone_margin"),
    ];
    for (p, name) in cases {
        match generate(&p) {
            Err(SynthError::Param { name: got, message }) => {
                assert_eq!(got, name, "{message}");
                assert!(!message.is_empty());
            }
            other => panic!("{name}: expected a parameter error, got {other:?}"),
        }
    }
    // In 2D σ_zz is ignored: the default (3D) stress works.
    let p2 = SynthParams { dim: Dim::Two, n_grains: 50, ..Default::default() };
    let s2 = generate(&p2).unwrap();
    assert!(s2.true_stress.iter().all(|t| t.0[(2, 2)] == 0.0));
    // Tensile stresses are fine when only equilibrium is asked for.
    let p = SynthParams { admissibility: Admissibility::EquilibriumOnly, boundary_stress: Mat3::from_diagonal(&Vec3::new(-1e5, 1e5, -1e5)), ..ok };
    assert!(generate(&p).is_ok());
}

#[test]
fn square_lattice_forces_are_exact() {
    let (d, t, sxx, syy) = (1e-3, 2e-3, -1e5, -3e5);
    let s = square_lattice_2d(4, 3, d, t, sxx, syy).unwrap();
    assert_eq!(s.fabric.grains.len(), 12);
    // 3 rows × 5 horizontal contacts (2 on walls) + 4 columns × 4 vertical ones.
    assert_eq!(s.fabric.contacts.len(), 3 * 5 + 4 * 4);
    for ((fnn, ft), c) in normal_tangential(&s).into_iter().zip(&s.fabric.contacts) {
        let n = s.fabric.normal(c).unwrap();
        let want = if n.x.abs() > 0.5 { -sxx * d * t } else { -syy * d * t };
        assert!((fnn - want).abs() <= 1e-15 * want.abs());
        assert_eq!(ft, 0.0);
    }
    let sigma = Mat3::from_diagonal(&Vec3::new(sxx, syy, 0.0));
    check_walls_and_identity(&s, &sigma);
    check_stresses(&s);
    let (rf, rm) = equilibrium_residual(&s);
    assert!(rf < 1e-15 && rm < 1e-15);
    for st in &s.true_stress {
        assert!((st.0 - sigma * (4.0 / std::f64::consts::PI)).amax() <= 1e-12 * sigma.amax());
    }
    assert!((s.volume - 4.0 * 3.0 * d * d * t).abs() < 1e-20);
    let err = recover_dense(&s);
    assert!(err < 1e-9, "{err:e}");
}

#[test]
fn simple_cubic_forces_are_exact() {
    let (d, st) = (2e-3, [-1e5, -2e5, -3e5]);
    let s = simple_cubic_3d(3, 2, 2, d, st).unwrap();
    assert_eq!(s.fabric.grains.len(), 12);
    assert_eq!(s.fabric.contacts.len(), 2 * 2 * 4 + 3 * 2 * 3 + 3 * 2 * 3);
    for ((fnn, ft), c) in normal_tangential(&s).into_iter().zip(&s.fabric.contacts) {
        let axis = s.fabric.normal(c).unwrap().iamax();
        assert!((fnn + st[axis] * d * d).abs() <= 1e-15 * fnn.abs());
        assert_eq!(ft, 0.0);
    }
    let sigma = Mat3::from_diagonal(&Vec3::new(st[0], st[1], st[2]));
    check_walls_and_identity(&s, &sigma);
    check_stresses(&s);
    for t in &s.true_stress {
        assert!((t.0 - sigma * (6.0 / std::f64::consts::PI)).amax() <= 1e-12 * sigma.amax());
    }
    assert!(matches!(simple_cubic_3d(0, 1, 1, d, st), Err(SynthError::Param { .. })));
    assert!(matches!(square_lattice_2d(1, 1, -1.0, 1.0, -1.0, -1.0), Err(SynthError::Param { .. })));
}

#[test]
#[ignore]
fn debug_one() {
    let dim = if std::env::var("D2").is_ok() { Dim::Two } else { Dim::Three };
    let n: usize = std::env::var("N").map(|v| v.parse().unwrap()).unwrap_or(300);
    let mu: f64 = std::env::var("MU").map(|v| v.parse().unwrap()).unwrap_or(0.0);
    let seed: u64 = std::env::var("SEED").map(|v| v.parse().unwrap()).unwrap_or(1);
    let t = std::time::Instant::now();
    let s = generate(&SynthParams { seed, ..params(dim, n, mu) });
    match s {
        Ok(s) => eprintln!("Z {:.2} eq {:?} {:?}", z_mean(&s), equilibrium_residual(&s), t.elapsed()),
        Err(e) => eprintln!("{e} {:?}", t.elapsed()),
    }
}

#[test]
fn projection_is_the_minimal_norm_correction() {
    // The block-scaled CGLS of `network::project` against the dense pseudo-inverse: from an
    // arbitrary start x0, the projection must land on K x = rhs at round-off, with the correction
    // Δ = x − x0 equal to K⁺(rhs − K x0), the minimal-norm one (whatever the row scaling).
    for dim in [Dim::Three, Dim::Two] {
        let p = SynthParams { admissibility: Admissibility::EquilibriumOnly, ..params(dim, 60, 0.5) };
        let p = SynthParams { boundary_stress: plane_stress(p.dim, &p.boundary_stress), ..p };
        let packing = pack::pack(&p, 0).unwrap();
        let contacts = pack::detect_contacts(dim, &packing, p.gap_tol);
        let walls = box_walls(dim, &packing.lo, &packing.hi, p.thickness);
        let l0 = p.mean_radius;
        let smax = (0..3).map(|i| p.boundary_stress[(i, i)].abs()).fold(0.0, f64::max);
        let f0 = if dim == Dim::Two { smax * l0 * p.thickness } else { smax * l0 * l0 };
        let eq = network::build(&p, &packing, &contacts, &walls, f0, l0);
        let nv = eq.basis.len();
        let x0: Vec<f64> = (0..nv).map(|j| 1.0 + 0.5 * ((j as f64) * 0.37).sin()).collect();
        let x = network::project(&eq, x0.clone(), &vec![true; nv]).unwrap();
        let mut k = nalgebra::DMatrix::<f64>::zeros(eq.n_rows, nv);
        for c in 0..nv {
            for q in eq.col_ptr[c]..eq.col_ptr[c + 1] {
                k[(eq.row_idx[q], c)] += eq.val[q];
            }
        }
        let xv = nalgebra::DVector::from_vec(x.clone());
        let x0v = nalgebra::DVector::from_vec(x0);
        let rhs = nalgebra::DVector::from_vec(eq.rhs.clone());
        let res = &rhs - &k * &xv;
        let scale = rhs.amax().max(xv.amax());
        assert!(res.amax() <= 1e-13 * scale, "{dim:?}: residual {:e} of {scale:e}", res.amax());
        let delta_ref = k.clone().pseudo_inverse(1e-10).unwrap() * (&rhs - &k * &x0v);
        let delta = &xv - &x0v;
        let d = (&delta - &delta_ref).norm() / delta_ref.norm();
        assert!(d < 1e-9, "{dim:?}: correction differs from K⁺ res by {d:e}");
    }
}
