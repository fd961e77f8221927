use super::*;
use crate::tensor::sym_from_voigt;
use nalgebra::{Rotation3, Unit, Vector3};
use std::path::PathBuf;

fn rot(axis: Vector3<f64>, deg: f64) -> Mat3 {
    Rotation3::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians()).into_inner()
}

fn p() -> PathBuf {
    PathBuf::from("material.toml")
}

#[test]
fn rotating_crystal_and_strain_together_leaves_crystal_stress_unchanged() {
    let m = Material::preset("alpha-quartz").unwrap();
    let eps_c = sym_from_voigt([1e-3, -4e-4, 2e-4, 3e-4, -2e-4, 1e-4]);
    let sig_c = m.stiffness.stress(&eps_c);
    for (axis, deg) in [(Vector3::new(0.2, 0.9, -0.4), 33.0), (Vector3::new(1.0, 0.0, 0.0), 90.0), (Vector3::new(-1.0, 2.0, 3.0), 151.0)] {
        let u = rot(axis, deg);
        let eps_s = u * eps_c * u.transpose();
        let s = m.stress(&eps_s, Some(&u)).unwrap();
        // σ_s = U σ_c Uᵀ exactly, and the invariants are those of σ_c.
        assert!((s.0 - u * sig_c * u.transpose()).amax() < 1e-3, "{axis} {deg}");
        assert!((s.0.trace() - sig_c.trace()).abs() < 1e-3);
        assert!((s.0.determinant() / sig_c.determinant() - 1.0).abs() < 1e-9);
    }
}

#[test]
fn isotropic_stress_is_the_same_in_any_orientation() {
    let m = Material::preset("glass").unwrap();
    let eps = sym_from_voigt([1e-3, -4e-4, 2e-4, 3e-4, -2e-4, 1e-4]);
    let s0 = m.stress(&eps, None).unwrap();
    let u = rot(Vector3::new(0.3, 0.1, 0.8), 64.0);
    let s1 = m.stress(&eps, Some(&u)).unwrap();
    assert!((s0.0 - s1.0).amax() < 1e-4);
    // And the anisotropic path with an isotropic C agrees as well.
    let iso = Material::crystal(LaueClass::Cubic, Stiffness::isotropic(72e9, 0.23).unwrap(), CrystalFrame::Hexrd);
    assert!((iso.stress(&eps, Some(&u)).unwrap().0 - s0.0).amax() < 1e-3);
    // σ = λ tr ε I + 2 μ ε.
    let (e, nu) = (72e9, 0.23);
    let lambda = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu));
    let mu = e / (2.0 * (1.0 + nu));
    let want = Mat3::identity() * (lambda * eps.trace()) + eps * (2.0 * mu);
    assert!((s0.0 - want).amax() < 1e-3);
}

#[test]
fn trigonal_stress_unchanged_by_120_degrees_about_c() {
    let m = Material::preset("corundum").unwrap();
    let eps_s = sym_from_voigt([2e-4, -1e-4, 3e-4, 1e-4, -5e-5, 7e-5]);
    let u = rot(Vector3::new(0.4, -0.3, 0.5), 47.0);
    let u120 = u * rot(Vector3::z(), 120.0);
    let a = m.stress(&eps_s, Some(&u)).unwrap();
    let b = m.stress(&eps_s, Some(&u120)).unwrap();
    assert!((a.0 - b.0).amax() < 1e-3);
    // 60° about c is not a symmetry of C (c14 ≠ 0).
    let c = m.stress(&eps_s, Some(&(u * rot(Vector3::z(), 60.0)))).unwrap();
    assert!((a.0 - c.0).amax() > 1e3);
}

#[test]
fn orientation_required_for_crystals() {
    let m = Material::preset("silicon").unwrap();
    let e = m.stress(&Mat3::identity(), None).unwrap_err();
    assert!(matches!(e, StressError::OrientationRequired { .. }));
    assert!(e.to_string().contains("orientation"), "{e}");
    let e = m.stress(&Mat3::identity(), Some(&(Mat3::identity() * 1.1))).unwrap_err();
    assert!(matches!(e, StressError::NotARotation { .. }), "{e}");
}

#[test]
fn fable_orientation_is_converted_to_the_hexrd_stiffness() {
    // One quartz grain described in both frames gives one stress.
    let hexrd = Material::preset("alpha-quartz").unwrap();
    let cell = hexrd.reference_cell.unwrap();
    let q = cell.frame_rotation(CrystalFrame::Fable, CrystalFrame::Hexrd); // x_h = Q x_f
    let u_h = rot(Vector3::new(0.1, 0.7, -0.2), 80.0);
    let u_f = u_h * q; // x_s = U_h x_h = U_h Q x_f
    let eps_s = sym_from_voigt([5e-4, -3e-4, 1e-4, 2e-4, 1e-4, -3e-4]);
    let want = hexrd.stress(&eps_s, Some(&u_h)).unwrap();
    let conv = hexrd.orientation_in_material_frame(&u_f, Some(CrystalFrame::Fable)).unwrap();
    assert!((conv - u_h).amax() < 1e-14);
    assert!((hexrd.stress(&eps_s, Some(&conv)).unwrap().0 - want.0).amax() < 1e-3);
    // Forgetting the conversion gives a different stress (the 30° matters for trigonal C).
    assert!((hexrd.stress(&eps_s, Some(&u_f)).unwrap().0 - want.0).amax() > 1e4);
    // The same material read with crystal_frame = "fable": its C is rotated, stresses agree.
    let fab = Material::from_toml(&p(), "preset = \"alpha-quartz\"\ncrystal_frame = \"fable\"\n").unwrap();
    assert_eq!(fab.frame, CrystalFrame::Fable);
    assert!((fab.stress(&eps_s, Some(&u_f)).unwrap().0 - want.0).amax() < 1e-3);
    // In the fable frame quartz has c15 and no c14.
    assert!(fab.stiffness.0[(0, 3)].abs() < 1.0 && (fab.stiffness.0[(0, 4)].abs() - 17.91e9).abs() < 1.0);
    // Without a cell, 30° about c is assumed for trigonal crystals.
    let mut nocell = hexrd.clone();
    nocell.reference_cell = None;
    assert!((nocell.orientation_in_material_frame(&u_f, Some(CrystalFrame::Fable)).unwrap() - u_h).amax() < 1e-14);
}

#[test]
fn ieee_1978_quartz_is_the_1949_crystal_turned_180_degrees() {
    let a = Material::preset("alpha-quartz").unwrap();
    let b = Material::preset("alpha-quartz-ieee1978").unwrap();
    assert!((a.stiffness.rotated(&rot(Vector3::z(), 180.0)).0 - b.stiffness.0).amax() < 1e-2);
}

#[test]
fn material_toml_forms() {
    let iso = Material::from_toml(&p(), "model = \"isotropic\"\nyoungs_modulus = 70\npoisson_ratio = 0.2\nstress_unit = \"GPa\"\n").unwrap();
    assert_eq!(iso.model, Model::Isotropic { youngs_modulus: 70e9, poisson_ratio: 0.2 });
    let hdr = Material::from_toml(&p(), "[material]\nmodel = \"isotropic\"\nyoungs_modulus = 70e3\npoisson_ratio = 0.2\nstress_unit = \"MPa\"\n").unwrap();
    assert!((hdr.stiffness.0 - iso.stiffness.0).amax() < 1e-3);
    let cu = Material::from_toml(
        &p(),
        "model = \"crystal\"\nsymmetry = \"cubic\"\nstiffness = { c11 = 141600.0, c12 = 127400.0, c44 = 94200.0 }\nstress_unit = \"MPa\"\nreference_cell = [5.77, 5.77, 5.77, 90, 90, 90]\nstrain_measure = \"small\"\n",
    )
    .unwrap();
    assert_eq!(cu.symmetry(), Some(LaueClass::Cubic));
    assert_eq!(cu.stiffness.0[(0, 1)], 127400e6);
    assert_eq!(cu.stiffness.0[(5, 5)], 94200e6);
    assert_eq!(cu.strain_measure, StrainMeasure::Small);
    assert_eq!(cu.reference_cell.unwrap().0[0], 5.77);
    let glass = Material::from_toml(&p(), "preset = \"glass\"\nstress_unit = \"GPa\"\n").unwrap();
    assert_eq!(glass.stiffness.0, Material::preset("glass").unwrap().stiffness.0);
    // Hexagonal constants need no crystal_frame: C is unchanged by the 30° about c between the
    // two frames (and by any turn about c).
    let ti = Material::from_toml(&p(), "model = \"crystal\"\nsymmetry = \"hexagonal\"\nstiffness = { c11 = 162.4, c12 = 92.0, c13 = 69.0, c33 = 180.7, c44 = 46.7 }\nstress_unit = \"GPa\"\n").unwrap();
    for deg in [30.0, 17.0] {
        assert!((ti.stiffness.rotated(&rot(Vector3::z(), deg)).0 - ti.stiffness.0).amax() < 1e-4 * 162.4e9);
    }
    let q = Material::from_toml(&p(), "model = \"crystal\"\npreset = \"quartz\"\n").unwrap();
    assert_eq!(q.preset, Some("alpha-quartz"));
    assert_eq!(q.strain_measure, StrainMeasure::Biot);
}

fn err(text: &str) -> InputError {
    Material::from_toml(&p(), text).unwrap_err()
}

#[test]
fn material_toml_errors_name_the_line() {
    let e = err("model = \"isotropic\"\nyoungs_modulus = 70\npoisson_ratio = 0.2\nstress_unit = \"GPa\"\ncolour = 1\n");
    assert_eq!(e.line, Some(5), "{e}");
    assert!(e.to_string().starts_with("material.toml:5:"), "{e}");
    let e = err("model = \"crystal\"\nsymmetry = \"cubic\"\nstiffness = { c11 = 1.0, c12 = 0.5 }\nstress_unit = \"GPa\"\n");
    assert_eq!(e.line, Some(3), "{e}");
    assert!(e.message.contains("c44"), "{e}");
    let e = err("model = \"crystal\"\nsymmetry = \"cubic\"\nstiffness = { c11 = 1.0, c12 = 0.5, c44 = 0.3 }\n");
    assert!(e.message.contains("stress_unit"), "{e}");
    let e = err("model = \"crystal\"\nsymmetry = \"trigonal\"\nstiffness = { c11 = 86.74, c12 = 6.99, c13 = 11.91, c14 = -17.91, c33 = 107.2, c44 = 57.94 }\nstress_unit = \"GPa\"\n");
    assert!(e.message.contains("crystal_frame"), "{e}");
    let e = err("preset = \"unobtainium\"\n");
    assert_eq!(e.line, Some(1));
    assert!(e.message.contains("alpha-quartz"), "{e}");
    // Beside a preset, stress_unit is accepted (the issue lists it with preset) but must be a unit.
    let e = err("preset = \"glass\"\nstress_unit = \"psi\"\n");
    assert_eq!(e.line, Some(2), "{e}");
    let e = err("preset = \"glass\"\nyoungs_modulus = 70\n");
    assert_eq!(e.line, Some(2), "{e}");
    let e = err("model = \"crystal\"\nsymmetry = \"cubic\"\nstress_unit = \"GPa\"\nreference_cell = [1, 2, 3]\nstiffness = { c11 = 1.0, c12 = 0.5, c44 = 0.3 }\n");
    assert_eq!(e.line, Some(4), "{e}");
    let e = err("model = \"isotropic\"\nyoungs_modulus = 70\npoisson_ratio = 0.2\nstress_unit = \"psi\"\n");
    assert_eq!(e.line, Some(4), "{e}");
    let e = err("model = \"isotropic\"\nyoungs_modulus = \"seventy\"\n");
    assert_eq!(e.line, Some(2), "{e}");
    let e = err("model = \"crystal\"\nsymmetry = \"cubic\"\nstiffness = { c11 = 1.0, c12 = 0.5, c44 = 0.3, c14 = 0.1 }\nstress_unit = \"GPa\"\n");
    assert!(e.message.contains("c14"), "{e}");
    let e = err("youngs_modulus = 70\n");
    assert!(e.message.contains("model"), "{e}");
}

#[test]
fn strain_measures_of_a_stretch() {
    let v = Mat3::from_diagonal(&Vector3::new(1.01, 0.99, 1.0));
    let r = rot(Vector3::new(1.0, 1.0, 0.0), 40.0);
    let vr = r * v * r.transpose();
    let b = StrainMeasure::Biot.of_stretch(&vr);
    let l = StrainMeasure::Log.of_stretch(&vr);
    let g = StrainMeasure::GreenLagrange.of_stretch(&vr);
    assert!((b - (vr - Mat3::identity())).amax() < 1e-15);
    assert!((r.transpose() * l * r - Mat3::from_diagonal(&Vector3::new(1.01f64.ln(), 0.99f64.ln(), 0.0))).amax() < 1e-15);
    assert!((g - (vr * vr - Mat3::identity()) * 0.5).amax() < 1e-15);
    for m in [StrainMeasure::Biot, StrainMeasure::Log, StrainMeasure::GreenLagrange] {
        assert!((m.stretch_of(&m.of_stretch(&vr)) - vr).amax() < 1e-14, "{m}");
    }
}

#[test]
fn strain_of_stress_inverts_hookes_law_for_a_rotated_crystal() {
    let m = Material::preset("alpha-quartz").unwrap();
    let u = nalgebra::Rotation3::new(crate::tensor::Vec3::new(0.3, -1.1, 0.7)).into_inner();
    let eps = crate::tensor::sym_from_voigt([1e-3, -4e-4, 2e-4, 3e-4, -1e-4, 5e-4]);
    let sig = m.stress(&eps, Some(&u)).unwrap();
    let back = m.strain_of_stress(&sig.0, Some(&u)).unwrap();
    assert!((back - eps).amax() < 1e-15, "{}", (back - eps).amax());
    // Isotropic: uniaxial stress gives ε_xx = σ/E and ε_yy = −νσ/E.
    let iso = Material::isotropic(70e9, 0.25).unwrap();
    let e = iso.strain_of_stress(&Mat3::from_diagonal(&crate::tensor::Vec3::new(70e6, 0.0, 0.0)), None).unwrap();
    assert!((e[(0, 0)] - 1e-3).abs() < 1e-15 && (e[(1, 1)] + 2.5e-4).abs() < 1e-15 && e[(0, 1)].abs() < 1e-18, "{e}");
}

/// The stress std of a grain is the RMS of its stress components' stds when the six tensor
/// strain components carry independent noise of std s: checked by Monte-Carlo (40,000 draws, a
/// rotated quartz crystal and isotropic glass; the sampling error of the mean variance is ≈ 0.3 %).
#[test]
fn stress_std_is_the_rms_of_the_component_stds_under_strain_noise() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let s = 1e-4;
    for (name, u) in [("quartz", Some(rot(Vector3::new(1.0, 2.0, -0.5), 37.0))), ("glass", None)] {
        let m = Material::preset(name).unwrap();
        let n = 40_000;
        let mut var = [0.0; 6];
        for _ in 0..n {
            let e: [f64; 6] = std::array::from_fn(|_| { let z: f64 = StandardNormal.sample(&mut rng); s * z });
            let sig = crate::tensor::voigt_of_sym(&m.stress(&sym_from_voigt(e), u.as_ref()).unwrap().0);
            for k in 0..6 {
                var[k] += sig[k] * sig[k] / n as f64;
            }
        }
        let rms = (var.iter().sum::<f64>() / 6.0).sqrt();
        let got = m.stress_std(s, u.as_ref());
        assert!((got - rms).abs() < 0.01 * rms, "{name}: {got:e} against the Monte-Carlo {rms:e}");
        // The former bound, ‖C‖ s, is well above it.
        assert!(m.stiffness.norm() * s > 1.2 * got, "{name}");
    }
}

#[test]
fn an_isotropic_constant_out_of_range_is_named_by_its_key() {
    for (text, key, line) in [
        ("model = \"isotropic\"\nyoungs_modulus = 70\npoisson_ratio = 0.5\nstress_unit = \"GPa\"\n", "poisson_ratio", 3),
        ("model = \"isotropic\"\nyoungs_modulus = -70\npoisson_ratio = 0.2\nstress_unit = \"GPa\"\n", "youngs_modulus", 2),
    ] {
        let e = Material::from_toml(&p(), text).unwrap_err();
        assert_eq!(e.column.as_deref(), Some(key), "{e}");
        assert_eq!(e.line, Some(line), "{e}");
    }
}
