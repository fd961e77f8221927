// Fixture values are copied with all their printed digits.
#![allow(clippy::excessive_precision, clippy::type_complexity)]

use super::*;
use crate::constitutive::{LaueClass, Stiffness};
use crate::units::InputUnits;
use std::path::PathBuf;

fn fixtures() -> PathBuf {
    PathBuf::from(
        std::env::var("GRAINFORCE_FIXTURES").unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/fixtures").to_string()),
    )
}

fn fx(rel: &str) -> PathBuf {
    fixtures().join(rel)
}

/// Writes `text` to a file named `name` in a fresh temporary directory.
fn temp_file(name: &str, text: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    std::fs::write(&p, text).unwrap();
    (dir, p)
}

/// The fixture's text with line `line` (1-based) replaced by `f(line)`.
fn edit_line(src: &Path, line: usize, f: impl Fn(&str) -> String) -> String {
    let text = std::fs::read_to_string(src).unwrap();
    let mut out = String::new();
    for (i, l) in text.lines().enumerate() {
        if i + 1 == line {
            out.push_str(&f(l));
        } else {
            out.push_str(l);
        }
        out.push('\n');
    }
    out
}

fn assert_located(e: &InputError, file: &Path, line: usize, needle: &str) {
    let s = e.to_string();
    assert!(s.starts_with(&format!("{}:{line}:", file.display())), "expected {}:{line}: …, got: {s}", file.display());
    assert!(s.contains(needle), "expected '{needle}' in: {s}");
}

// ---------------------------------------------------------------- HEXRD

#[test]
fn hexrd_ruby_single_by_hand() {
    let p = fx("hexrd/ruby-single-scan0.grains.out");
    let log = ReadOptions { strain_measure: StrainMeasure::Log, ..ReadOptions::default() };
    let g = read_hexrd(&p, &log).unwrap();
    assert_eq!(g.len(), 1);
    let g = &g[0];
    assert_eq!((g.id, g.line), (0, 2));
    assert_eq!(g.quality.completeness, Some(1.0));
    assert_eq!(g.quality.chi2, Some(1.174290e-04));
    // t_vec_c in mm → m.
    assert_eq!(g.position, Vec3::new(3.7178373363421584e-03, -3.4431142257553514e-04, -6.5611013920972820e-05) * 1e-3);
    // ln(V_s) columns as plain tensor components: [0,0], [1,1], [2,2], [1,2], [0,2], [0,1].
    assert_eq!(g.strain[(0, 0)], -1.7899552520236116e-04);
    assert_eq!(g.strain[(2, 2)], -1.9363600225173909e-04);
    assert_eq!(g.strain[(1, 2)], 7.7471426212444082e-07);
    assert_eq!(g.strain[(2, 1)], 7.7471426212444082e-07);
    assert_eq!(g.strain[(0, 2)], -3.7276622885141345e-06);
    assert_eq!(g.strain[(0, 1)], -5.2882613208036980e-06);
    // A strain-free single crystal: a near-hydrostatic −1.8e-4 (reference-cell mismatch), shears < 1e-5.
    assert!(g.strain.trace() / 3.0 < -1.7e-4 && g.strain.trace() / 3.0 > -2.0e-4);
    assert!(g.strain[(0, 1)].abs().max(g.strain[(0, 2)].abs()).max(g.strain[(1, 2)].abs()) < 1e-5);
    // Orientation: Rodrigues' formula for the rotation vector exp_map_c, by hand.
    let w = Vec3::new(6.6909374023432477e-01, -9.8663099205794291e-01, 7.3677248443066823e-01);
    let th = w.norm();
    let k = w / th;
    let kx = Mat3::new(0.0, -k.z, k.y, k.z, 0.0, -k.x, -k.y, k.x, 0.0);
    let r = Mat3::identity() + kx * th.sin() + kx * kx * (1.0 - th.cos());
    let u = g.orientation.unwrap();
    assert!((u - r).amax() < 1e-15);
    assert!((u * k - k).norm() < 1e-15, "the axis is invariant");
    assert_eq!(g.frame, Some(CrystalFrame::Hexrd));
    // Biot (default): V − I with V = exp(ln V); ≈ ln V + (ln V)²/2.
    let b = &read_hexrd(&p, &ReadOptions::default()).unwrap()[0];
    let want = g.strain + g.strain * g.strain * 0.5;
    assert!((b.strain - want).amax() < 1e-11);
}

#[test]
fn hexrd_sqrt2_columns_agree_with_log_columns() {
    for f in ["ruby-single-scan0", "ruby-multi-dexelas", "alpha-zr-state0000"] {
        let p = fx(&format!("hexrd/{f}.grains.out"));
        let rows = hexrd::parse_rows(&p).unwrap();
        assert!(!rows.is_empty());
        for r in rows {
            let ln_v = r.log_stretch();
            let v = StrainMeasure::Log.stretch_of(&ln_v);
            let inv = r.inv_stretch();
            assert!((v * inv - Mat3::identity()).amax() < 1e-14, "{f} grain {}", r.id);
            // Without dividing by √2 the off-diagonals would not agree (the check can fail).
            let r2 = std::f64::consts::SQRT_2;
            let raw = crate::tensor::sym_from_voigt([r.values[9], r.values[10], r.values[11], r.values[12], r.values[13], r.values[14]]);
            if inv[(0, 1)].abs() > 1e-6 {
                assert!(((raw - inv)[(0, 1)]).abs() > 0.1 * inv[(0, 1)].abs() * (r2 - 1.0));
            }
        }
    }
}

#[test]
fn hexrd_multi_and_zirconium() {
    let multi = read_hexrd(&fx("hexrd/ruby-multi-dexelas.grains.out"), &ReadOptions::default()).unwrap();
    assert_eq!(multi.iter().map(|g| g.id).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert_eq!(multi[1].position, Vec3::new(1.9399107857596323e-02, -2.4990558818353753e-01, 3.4984556842304854e-01) * 1e-3);
    assert!(multi.iter().all(|g| g.strain.amax() < 2e-4));
    let zr = read_hexrd(&fx("hexrd/alpha-zr-state0000.grains.out"), &ReadOptions::default()).unwrap();
    // Grain 1 is strained 2.3 % along x: Biot and log differ at second order, visibly.
    let lnv: f64 = 2.3302220345791221e-02;
    assert!((zr[1].strain[(0, 0)] - (lnv.exp() - 1.0)).abs() < 1e-5);
    // Biot from the series V = exp(L) = I + L + L²/2 + L³/6 + L⁴/24 (|L| ≈ 2.3e-2: remainder < 1e-9).
    let logs = read_hexrd(&fx("hexrd/alpha-zr-state0000.grains.out"), &ReadOptions { strain_measure: StrainMeasure::Log, ..ReadOptions::default() }).unwrap();
    let l = logs[1].strain;
    let series = l + l * l / 2.0 + l * l * l / 6.0 + l * l * l * l / 24.0;
    assert!((zr[1].strain - series).amax() < 1e-9);
    assert!((zr[1].strain - l).amax() > 2e-4, "the measures differ visibly at 2 % strain");
    // Green–Lagrange (V² − I)/2 = B + B²/2 with B = V − I.
    let g = ReadOptions { strain_measure: StrainMeasure::GreenLagrange, ..ReadOptions::default() };
    let zr_g = read_hexrd(&fx("hexrd/alpha-zr-state0000.grains.out"), &g).unwrap();
    let b = zr[1].strain;
    assert!((zr_g[1].strain - (b + b * b / 2.0)).amax() < 1e-15);
}

#[test]
fn hexrd_malformed() {
    let src = fx("hexrd/ruby-multi-dexelas.grains.out");
    let cases: Vec<(Box<dyn Fn(&str) -> String>, &str)> = vec![
        (Box::new(|l: &str| l.split_whitespace().take(20).collect::<Vec<_>>().join(" ")), "20 numbers"),
        (Box::new(|l: &str| l.replacen("0.814560", "abc", 1)), "column 'completeness': 'abc' is not a number"),
        (Box::new(|l: &str| l.replacen("1.468442e-04", "nan", 1)), "column 'chi^2': 'nan' is not finite"),
        (Box::new(|l: &str| l.replacen("1 ", "0 ", 1)), "appears twice"),
        (Box::new(|l: &str| l.replacen("1.0000785782527200e+00", "1.1", 1)), "disagree"),
    ];
    for (edit, needle) in cases {
        let (_d, p) = temp_file("grains.out", &edit_line(&src, 3, &*edit));
        let e = read_hexrd(&p, &ReadOptions::default()).unwrap_err();
        assert_located(&e, &p, 3, needle);
    }
    let (_d, p) = temp_file("grains.out", "# only a header\n");
    assert!(read_hexrd(&p, &ReadOptions::default()).unwrap_err().to_string().contains("no grain rows"));
}

// ---------------------------------------------------------------- ImageD11

fn cualbe_options(measure: StrainMeasure) -> ReadOptions {
    ReadOptions {
        length_unit: Some(LengthUnit::Um),
        reference_cell: Some(UnitCell::new([5.77, 5.77, 5.77, 90.0, 90.0, 90.0]).unwrap()),
        strain_measure: measure,
        ..ReadOptions::default()
    }
}

/// test.out rows: cell[6], u[9], eps_c[6], eps_s[6] (%), sig_c[6], sig_s[6] (MPa), shear order 12 13 23.
fn test_out() -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(fx("imaged11/test.out")).unwrap();
    let mut lines = text.lines().skip_while(|l| !l.starts_with("###"));
    lines.next();
    let header = lines.next().unwrap();
    let cols: Vec<&str> = header.split_whitespace().collect();
    assert_eq!(cols.len(), 39);
    assert_eq!(&cols[15..21], &["eps11_c", "eps22_c", "eps33_c", "eps12_c", "eps13_c", "eps23_c"]);
    assert_eq!(cols[27], "sig11_c");
    lines.map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect()).collect()
}

fn fable6(m: &Mat3) -> [f64; 6] {
    [m[(0, 0)], m[(1, 1)], m[(2, 2)], m[(0, 1)], m[(0, 2)], m[(1, 2)]]
}

#[test]
fn imaged11_cualbe_reproduces_test_out() {
    let p = fx("imaged11/CuAlBe_scan10.map");
    let grains = read_imaged11_map(&p, &cualbe_options(StrainMeasure::Small)).unwrap();
    let reference = test_out();
    assert_eq!(grains.len(), 101);
    assert_eq!(reference.len(), 101);
    // The stiffness of test.par (MPa), so that stresses come out in MPa as in test.out.
    let mut c = std::collections::BTreeMap::new();
    c.insert("c11".to_string(), 141600.0);
    c.insert("c12".to_string(), 127400.0);
    c.insert("c44".to_string(), 94200.0);
    let mat = Material::crystal(LaueClass::Cubic, Stiffness::from_constants(LaueClass::Cubic, &c).unwrap(), CrystalFrame::Fable);
    let (mut de, mut ds, mut du) = (0.0f64, 0.0f64, 0.0f64);
    for (k, (g, r)) in grains.iter().zip(&reference).enumerate() {
        assert_eq!(g.id, k as i64);
        let u = g.orientation.unwrap();
        for i in 0..9 {
            du = du.max((u[(i / 3, i % 3)] - r[6 + i]).abs());
        }
        let eps_c = u.transpose() * g.strain * u;
        for (a, b) in fable6(&eps_c).iter().zip(&r[15..21]).chain(fable6(&g.strain).iter().zip(&r[21..27])) {
            de = de.max((100.0 * a - b).abs());
        }
        let sig_s = mat.stress(&g.strain, Some(&u)).unwrap().0;
        let sig_c = u.transpose() * sig_s * u;
        for (a, b) in fable6(&sig_c).iter().zip(&r[27..33]).chain(fable6(&sig_s).iter().zip(&r[33..39])) {
            ds = ds.max((a - b).abs());
        }
    }
    eprintln!("test.out: max |Δε| = {de:e} %, max |Δσ| = {ds:e} MPa, max |ΔU| = {du:e}");
    // test.out prints strains (in %) and stresses with 16–17 significant digits and U with 6 decimals.
    assert!(de < 1e-11, "strain deviation {de} %");
    assert!(ds < 1e-8, "stress deviation {ds} MPa");
    assert!(du < 5.1e-7, "orientation deviation {du}");
    // First grain: #translation µm → m, #npks.
    assert_eq!(grains[0].position, Vec3::new(-36.3612, -315.719, 231.499) * 1e-6);
    assert_eq!(grains[0].quality.npks, Some(322));
    assert_eq!(grains[0].line, 7);
    assert_eq!(grains[0].frame, Some(CrystalFrame::Fable));
    // Biot (the default) differs from xfab's small strain only at second order.
    let biot = read_imaged11_map(&p, &cualbe_options(StrainMeasure::Biot)).unwrap();
    let mut d = 0.0f64;
    for (a, b) in biot.iter().zip(&grains) {
        d = d.max((a.strain - b.strain).amax());
        let rel = a.orientation.unwrap().transpose() * b.orientation.unwrap();
        assert!((rel - Mat3::identity()).amax() < 1e-2);
    }
    assert!(d > 1e-7 && d < 5e-5, "Biot − small = {d}");
}

#[test]
fn imaged11_stretch_recovers_a_known_deformation() {
    // Generated truth: strain the reference lattice by V, rotate by R; the reader returns both.
    let cell = UnitCell::new([4.9134, 4.9134, 5.4052, 90.0, 90.0, 120.0]).unwrap();
    let r = nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(nalgebra::Vector3::new(0.3, -0.5, 0.8)), 1.1).into_inner();
    let eps = crate::tensor::sym_from_voigt([1e-3, -5e-4, 2e-4, 3e-4, -1e-4, 4e-4]);
    for m in [StrainMeasure::Biot, StrainMeasure::Log, StrainMeasure::GreenLagrange] {
        let v = m.stretch_of(&eps);
        let a = v * r * cell.direct(CrystalFrame::Fable);
        let (e, u) = strain_from_ubi(&a.transpose(), &cell, m).unwrap();
        assert!((e - eps).amax() < 1e-14, "{m}: {}", (e - eps).amax());
        assert!((u - r).amax() < 1e-14, "{m}: {}", (u - r).amax());
    }
    let bad = -Mat3::identity() * 5.0;
    assert!(strain_from_ubi(&bad, &cell, StrainMeasure::Biot).unwrap_err().contains("left-handed"));
}

#[test]
fn imaged11_eu3_single_grain() {
    let p = fx("imaged11/eu3.map");
    let o = ReadOptions {
        length_unit: Some(LengthUnit::Um),
        reference_cell: Some(UnitCell::new([7.8, 7.8, 7.8, 90.0, 90.0, 90.0]).unwrap()),
        ..ReadOptions::default()
    };
    let g = read_imaged11_map(&p, &o).unwrap();
    assert_eq!(g.len(), 1);
    assert_eq!(g[0].quality.npks, Some(576));
    assert_eq!(g[0].position, Vec3::new(-12.898, 39.9052, 6.86196) * 1e-6);
}

#[test]
fn imaged11_malformed() {
    let src = fx("imaged11/CuAlBe_scan10.map");
    let o = cualbe_options(StrainMeasure::Biot);
    // Line 7 is the first UBI row, 8 and 9 the next, 11 the next grain's #translation.
    let cases: Vec<(usize, Box<dyn Fn(&str) -> String>, usize, &str)> = vec![
        (8, Box::new(|_: &str| String::new()), 11, "only 2 of its 3 rows"),
        (8, Box::new(|_: &str| "-3.010365 4.528292".into()), 8, "3 numbers, found 2"),
        (8, Box::new(|_: &str| "-3.010365 x4.528292 -1.886741".into()), 8, "column 'UBI[1,1]': 'x4.528292' is not a number"),
        (9, Box::new(|_: &str| "2.711037 NaN 3.827294".into()), 9, "not finite"),
        (1, Box::new(|_: &str| "#translation: -36.3612 -315.719".into()), 1, "3 numbers, found 2"),
        (4, Box::new(|_: &str| "#npks many".into()), 4, "column 'npks'"),
        (7, Box::new(|_: &str| "-4.111701 -1.106425 3.929300".into()), 7, "left-handed"),
    ];
    for (line, edit, at, needle) in cases {
        let (_d, p) = temp_file("g.map", &edit_line(&src, line, &*edit));
        let e = read_imaged11_map(&p, &o).unwrap_err();
        assert_located(&e, &p, at, needle);
    }
    // Truncated file: ends inside a UBI.
    let text = std::fs::read_to_string(&src).unwrap();
    let cut: String = text.lines().take(8).map(|l| format!("{l}\n")).collect();
    let (_d, p) = temp_file("cut.map", &cut);
    assert_located(&read_imaged11_map(&p, &o).unwrap_err(), &p, 8, "ends inside the UBI");
    // Missing cell and missing unit.
    let no_cell = ReadOptions { reference_cell: None, ..o.clone() };
    assert!(read_imaged11_map(&src, &no_cell).unwrap_err().to_string().contains("reference_cell"));
    let no_unit = ReadOptions { length_unit: None, ..o.clone() };
    assert!(read_imaged11_map(&src, &no_unit).unwrap_err().to_string().contains("length unit"));
}

#[test]
fn imaged11_h5_layout() {
    let map = fx("imaged11/CuAlBe_scan10.map");
    let o = cualbe_options(StrainMeasure::Biot);
    let from_map = read_imaged11_map(&map, &o).unwrap();
    // UBIs as printed in the map (first three grains), written in write_grain_file_h5's layout.
    let text = std::fs::read_to_string(&map).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .take(9)
        .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x_grains.h5");
    {
        let f = hdf5_metno::File::create(&p).unwrap();
        let g = f.create_group("grains").unwrap();
        for k in 0..3 {
            let sub = g.create_group(&k.to_string()).unwrap();
            let ubi: Vec<f64> = rows[3 * k..3 * k + 3].concat();
            sub.new_dataset::<f64>().shape((3, 3)).create("ubi").unwrap().write_raw(&ubi).unwrap();
            let t = from_map[k].position / 1e-6;
            sub.new_dataset::<f64>().shape(3).create("translation").unwrap().write_raw(&[t.x, t.y, t.z]).unwrap();
            let npks = from_map[k].quality.npks.unwrap();
            if k == 1 {
                // As ImageD11's write_grain_file_h5 stores it after reading a .map: text.
                let v: hdf5_metno::types::VarLenUnicode = format!("{npks}\n").parse().unwrap();
                sub.new_dataset::<hdf5_metno::types::VarLenUnicode>().create("npks").unwrap().write_scalar(&v).unwrap();
            } else {
                sub.new_dataset::<i64>().create("npks").unwrap().write_scalar(&(npks as i64)).unwrap();
            }
        }
    }
    let got = read_strain(&p, StrainFormat::Imaged11, &o).unwrap().grains;
    assert_eq!(got.len(), 3);
    for (a, b) in got.iter().zip(&from_map) {
        assert_eq!(a.id, b.id);
        assert!((a.strain - b.strain).amax() < 1e-15);
        assert!((a.position - b.position).amax() < 1e-15);
        assert_eq!(a.quality.npks, b.quality.npks);
    }
    // Malformed: a 2×3 UBI, and no grains group.
    let bad = dir.path().join("bad_grains.h5");
    {
        let f = hdf5_metno::File::create(&bad).unwrap();
        let sub = f.create_group("grains").unwrap().create_group("0").unwrap();
        sub.new_dataset::<f64>().shape((2, 3)).create("ubi").unwrap().write_raw(&[0.0; 6]).unwrap();
    }
    let e = read_imaged11_h5(&bad, &o).unwrap_err();
    assert!(e.to_string().contains("bad_grains.h5: column 'grains/0/ubi': shape [2, 3]"), "{e}");
    // npks as text that is not a number.
    let bad_npks = dir.path().join("npks_grains.h5");
    {
        let f = hdf5_metno::File::create(&bad_npks).unwrap();
        let sub = f.create_group("grains").unwrap().create_group("0").unwrap();
        sub.new_dataset::<f64>().shape((3, 3)).create("ubi").unwrap().write_raw(&rows[0..3].concat()).unwrap();
        let v: hdf5_metno::types::VarLenUnicode = "many".parse().unwrap();
        sub.new_dataset::<hdf5_metno::types::VarLenUnicode>().create("npks").unwrap().write_scalar(&v).unwrap();
    }
    let e = read_imaged11_h5(&bad_npks, &o).unwrap_err();
    assert!(e.to_string().contains("npks_grains.h5: column 'grains/0/npks': npks 'many' is not a count"), "{e}");
    let empty = dir.path().join("empty.h5");
    hdf5_metno::File::create(&empty).unwrap();
    assert!(read_imaged11_h5(&empty, &o).unwrap_err().to_string().contains("no group 'grains'"));
}

// ---------------------------------------------------------------- MIDAS

#[test]
fn midas_grains_sim() {
    let p = fx("midas/GrainsSim.csv");
    let g = read_midas(&p, &ReadOptions::default()).unwrap();
    assert_eq!(g.len(), 250);
    assert_eq!(g[0].id, 1);
    assert_eq!(g[0].line, 10);
    assert!((g[0].position - Vec3::new(588.287193, -630.550267, -183.686664) * 1e-6).amax() < 1e-18);
    assert_eq!(g[0].quality.completeness, Some(1.0));
    assert!(g.iter().all(|x| x.strain == Mat3::zeros()));
    let u = g[0].orientation.unwrap();
    assert!((u[(0, 1)] - -0.813851).abs() < 2e-6 && (u[(2, 0)] - -0.920464).abs() < 2e-6);
    assert!((u.transpose() * u - Mat3::identity()).amax() < 1e-14);
}

#[test]
fn midas_strain_scaling_and_malformed() {
    let src = fx("midas/GrainsSim.csv");
    // eKen columns are × 10⁶: put 1000 in eKen11 (column 33) of the first grain.
    let (_d, p) = temp_file("Grains.csv", &edit_line(&src, 10, |l| {
        let mut f: Vec<String> = l.split('\t').map(String::from).collect();
        f[33] = "1000.0".into();
        f[35] = "-250".into(); // eKen13
        f.join("\t")
    }));
    let g = read_midas(&p, &ReadOptions::default()).unwrap();
    assert_eq!(g[0].strain[(0, 0)], 1e-3);
    assert_eq!(g[0].strain[(0, 2)], -0.5 * 250e-6); // symmetrised with eKen31 = 0
    let cases: Vec<(usize, Box<dyn Fn(&str) -> String>, usize, &str)> = vec![
        (10, Box::new(|l: &str| l.split('\t').take(20).collect::<Vec<_>>().join("\t")), 10, "20 fields where the header has 47"),
        (11, Box::new(|l: &str| l.replacen("0.958583", "zero", 1)), 11, "column 'O11': 'zero' is not a number"),
        (11, Box::new(|l: &str| l.replacen("-239.799567", "nan", 1)), 11, "column 'X': 'nan' is not finite"),
        (11, Box::new(|l: &str| l.replacen("0.958583", "0.5", 1)), 11, "not a rotation"),
        (9, Box::new(|l: &str| l.replacen("eKen22", "eKenXX", 1)), 9, "missing column eKen22"),
        (9, Box::new(|l: &str| l.trim_start_matches('%').to_string()), 8, "must name the columns, GrainID among them"),
    ];
    for (line, edit, at, needle) in cases {
        let (_d, p) = temp_file("Grains.csv", &edit_line(&src, line, &*edit));
        let e = read_midas(&p, &ReadOptions::default()).unwrap_err();
        assert_located(&e, &p, at, needle);
    }
    // A grain id twice (row 11 a copy of row 10): an error at the second, naming the first.
    let text = std::fs::read_to_string(&src).unwrap();
    let row10 = text.lines().nth(9).unwrap().to_string();
    let (_d, p) = temp_file("Grains.csv", &edit_line(&src, 11, |_| row10.clone()));
    let e = read_midas(&p, &ReadOptions::default()).unwrap_err();
    assert_located(&e, &p, 11, "appears twice (first on line 10)");
    assert_eq!(e.column.as_deref(), Some("GrainID"), "{e}");
    // No header at all.
    let body: String = text.lines().filter(|l| !l.starts_with('%')).map(|l| format!("{l}\n")).collect();
    let (_d, p) = temp_file("Grains.csv", &body);
    assert_located(&read_midas(&p, &ReadOptions::default()).unwrap_err(), &p, 1, "missing header");
}

// ---------------------------------------------------------------- tables, filters, stress table

#[test]
fn strain_table_round_trip_through_the_stress_command() {
    let dir = tempfile::tempdir().unwrap();
    let src = fx("hexrd/alpha-zr-state0000.grains.out");
    let mat = Material::preset("corundum").unwrap();
    let t = stress_table(&src, StrainFormat::Hexrd, &mat, &ReadOptions::for_material(&mat)).unwrap();
    assert_eq!(t.rows.len(), 3);
    let sp = dir.path().join("strain.csv");
    let stp = dir.path().join("stress.csv");
    write_strain_table(&sp, &t).unwrap();
    write_stress_table(&stp, &t).unwrap();
    let text = std::fs::read_to_string(&sp).unwrap();
    assert!(text.lines().any(|l| l.starts_with("grain,x,y,z,exx,eyy,ezz,eyz,exz,exy,u11,")), "{text}");
    let back = read_strain_table(&sp, Dim::Three, &InputUnits::default()).unwrap();
    for (a, r) in back.iter().zip(&t.rows) {
        let b = &r.grain;
        assert_eq!((a.id, a.position, a.strain, a.orientation), (b.id, b.position, b.strain, b.orientation));
        // The stress from the re-read table is the same.
        let s = mat.stress(&a.strain, a.orientation.as_ref()).unwrap();
        assert_eq!(s, r.stress);
    }
    let st = crate::fabric::tables::Table::read(&stp, &["grain", "x", "y", "z", "sxx", "syy", "szz", "syz", "sxz", "sxy"], &["std"]).unwrap();
    let rows: Vec<_> = st.rows().collect();
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[1].f64("sxy").unwrap(), t.rows[1].stress.voigt()[5]);
    assert_eq!(rows[2].f64("x").unwrap(), t.rows[2].grain.position.x);
}

#[test]
fn strain_table_forms_and_malformed() {
    let (_d, p) = temp_file(
        "strain.csv",
        "# comment\ngrain,exx,eyy,ezz,eyz,exz,exy,std\n1,1e-3,0,0,0,0,2e-4,1e-5\n2,0,1e-3,0,0,0,0,\n",
    );
    let g = read_strain_table(&p, Dim::Three, &InputUnits::default()).unwrap();
    assert_eq!(g.len(), 2);
    assert!(!g[0].position_known && g[0].orientation.is_none());
    assert_eq!(g[0].strain[(1, 0)], 2e-4);
    assert_eq!((g[0].strain_std, g[1].strain_std), (Some(1e-5), None));
    let (_d2, p2) = temp_file("s2.csv", "grain,x,y,exx,eyy,exy\n7,10,20,1e-3,-1e-3,5e-4\n");
    let units = InputUnits { length: LengthUnit::Um, ..InputUnits::default() };
    let g = read_strain_table(&p2, Dim::Two, &units).unwrap();
    assert!((g[0].position - Vec3::new(10e-6, 20e-6, 0.0)).amax() < 1e-20);
    assert_eq!(g[0].strain[(2, 2)], 0.0);
    // Positions without a declared unit are refused by read_strain.
    let e = read_strain(&p2, StrainFormat::Table, &ReadOptions { dim: Dim::Two, ..ReadOptions::default() }).unwrap_err();
    assert!(e.to_string().contains("length unit"), "{e}");
    let head = "grain,exx,eyy,ezz,eyz,exz,exy\n";
    let cases = [
        ("1,1e-3,0,0,0,0\n", "6 fields where the header has 7"),
        ("1,1e-3,0,0,0,0,zero\n", "column 'exy': 'zero' is not a number"),
        ("1,1e-3,0,NaN,0,0,0\n", "column 'ezz': 'NaN' is not finite"),
        ("1,,0,0,0,0,0\n", "column 'exx': empty"),
    ];
    for (row, needle) in cases {
        let (_d, p) = temp_file("strain.csv", &format!("{head}{row}"));
        let e = read_strain_table(&p, Dim::Three, &InputUnits::default()).unwrap_err();
        assert_located(&e, &p, 2, needle);
    }
    let (_d, p) = temp_file("strain.csv", "grain,exx,eyy,ezz,eyz,exz\n1,0,0,0,0,0\n");
    assert_located(&read_strain_table(&p, Dim::Three, &InputUnits::default()).unwrap_err(), &p, 1, "missing column exy");
}

#[test]
fn quality_filters_reject_with_reasons() {
    let p = fx("hexrd/ruby-multi-dexelas.grains.out");
    let o = ReadOptions { filter: QualityFilter { min_completeness: Some(0.814), ..QualityFilter::default() }, ..ReadOptions::default() };
    let out = read_strain(&p, StrainFormat::Hexrd, &o).unwrap();
    assert_eq!(out.grains.iter().map(|g| g.id).collect::<Vec<_>>(), vec![1, 2]);
    assert_eq!(out.rejected, vec![(0, "completeness 0.813584 < 0.814".to_string())]);
    let o = ReadOptions { filter: QualityFilter { max_chi2: Some(5e-4), ..QualityFilter::default() }, ..ReadOptions::default() };
    let out = read_strain(&p, StrainFormat::Hexrd, &o).unwrap();
    assert_eq!(out.rejected.iter().map(|r| r.0).collect::<Vec<_>>(), vec![2]);
    // npks: HEXRD does not give it, so the filter is an error rather than a silent pass.
    let o = ReadOptions { filter: QualityFilter { min_npks: Some(10), ..QualityFilter::default() }, ..ReadOptions::default() };
    assert!(read_strain(&p, StrainFormat::Hexrd, &o).unwrap_err().to_string().contains("min_npks"));
    // ImageD11 npks: grain 0 has 322 peaks.
    let mut o = cualbe_options(StrainMeasure::Biot);
    o.filter.min_npks = Some(323);
    let out = read_strain(&fx("imaged11/CuAlBe_scan10.map"), StrainFormat::Imaged11, &o).unwrap();
    assert!(out.rejected.iter().any(|r| r == &(0, "npks 322 < 323".to_string())));
    assert_eq!(out.grains.len() + out.rejected.len(), 101);
}

#[test]
fn stress_table_needs_orientations_for_crystals() {
    let (_d, p) = temp_file("strain.csv", "grain,exx,eyy,ezz,eyz,exz,exy\n1,1e-3,0,0,0,0,0\n");
    let quartz = Material::preset("alpha-quartz").unwrap();
    let e = stress_table(&p, StrainFormat::Table, &quartz, &ReadOptions::default()).unwrap_err();
    assert_located(&e, &p, 2, "no orientation");
    let glass = Material::preset("glass").unwrap();
    let t = stress_table(&p, StrainFormat::Table, &glass, &ReadOptions::default()).unwrap();
    // Uniaxial strain: σxx = (λ + 2μ) ε.
    let (e, nu): (f64, f64) = (72e9, 0.23);
    let m = e * (1.0 - nu) / ((1.0 + nu) * (1.0 - 2.0 * nu));
    assert!((t.rows[0].stress.0[(0, 0)] - m * 1e-3).abs() < 1e-3);
}

#[test]
fn stress_of_imaged11_grains_does_not_depend_on_the_material_frame() {
    // Cubic: the two frames coincide, so a material in either frame gives the same stress.
    let p = fx("imaged11/CuAlBe_scan10.map");
    let o = cualbe_options(StrainMeasure::Biot);
    let si = Material::preset("silicon").unwrap();
    let mut si_f = si.clone();
    si_f.frame = CrystalFrame::Fable;
    let a = stress_table(&p, StrainFormat::Imaged11, &si, &o).unwrap();
    let b = stress_table(&p, StrainFormat::Imaged11, &si_f, &o).unwrap();
    for (x, y) in a.rows.iter().zip(&b.rows) {
        assert!((x.stress.0 - y.stress.0).amax() < 1e-3);
    }
}

#[test]
fn format_names() {
    assert_eq!("HEXRD".parse::<StrainFormat>(), Ok(StrainFormat::Hexrd));
    assert_eq!("imaged11".parse::<StrainFormat>(), Ok(StrainFormat::Imaged11));
    assert_eq!("midas".parse::<StrainFormat>(), Ok(StrainFormat::Midas));
    assert_eq!("table".parse::<StrainFormat>(), Ok(StrainFormat::Table));
    assert!("fit2d".parse::<StrainFormat>().unwrap_err().contains("hexrd, imaged11, midas, table"));
}

#[test]
fn imaged11_quartz_grain_end_to_end_through_the_frame_conversion() {
    // Generated truth: a quartz grain with HEXRD-frame orientation U_h and Biot strain ε_s,
    // written as an ImageD11 UBI (Fable frame); stress_table with the HEXRD-frame preset must give
    // C:ε for U_h — only if the 30° between a and a* is handled.
    let quartz = Material::preset("alpha-quartz").unwrap();
    let cell = quartz.reference_cell.unwrap();
    let u_h = nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(nalgebra::Vector3::new(-0.2, 0.6, 0.3)), 0.9).into_inner();
    let eps = crate::tensor::sym_from_voigt([8e-4, -3e-4, 2e-4, -1e-4, 2.5e-4, 1.5e-4]);
    let a_s = (Mat3::identity() + eps) * u_h * cell.direct(CrystalFrame::Hexrd);
    let ubi = a_s.transpose();
    let mut text = String::from("#translation: 10 -20 30\n#npks 99\n#UBI:\n");
    for i in 0..3 {
        text.push_str(&format!("{} {} {}\n", ubi[(i, 0)], ubi[(i, 1)], ubi[(i, 2)]));
    }
    let (_d, p) = temp_file("quartz.map", &text);
    let o = ReadOptions { length_unit: Some(LengthUnit::Um), ..ReadOptions::for_material(&quartz) };
    let t = stress_table(&p, StrainFormat::Imaged11, &quartz, &o).unwrap();
    let want = quartz.stress(&eps, Some(&u_h)).unwrap();
    let row = &t.rows[0];
    assert!((row.grain.strain - eps).amax() < 1e-14);
    assert!((row.grain.orientation.unwrap() - u_h).amax() < 1e-14);
    assert!((row.stress.0 - want.0).amax() < 1e-2, "{} Pa", (row.stress.0 - want.0).amax());
    assert!((row.grain.position - Vec3::new(10e-6, -20e-6, 30e-6)).amax() < 1e-20);
    // Read raw, the orientation is the Fable one, 30° away about c.
    let raw = read_imaged11_map(&p, &o).unwrap();
    let rel = u_h.transpose() * raw[0].orientation.unwrap();
    let angle = ((rel.trace() - 1.0) / 2.0).acos().to_degrees();
    assert!((angle - 30.0).abs() < 1e-9, "{angle}");
}

#[test]
fn strain_std_becomes_a_stress_std() {
    let (_d, p) = temp_file("strain.csv", "grain,exx,eyy,ezz,eyz,exz,exy,std\n1,1e-3,0,0,0,0,0,1e-5\n2,0,0,0,0,0,0,\n");
    let glass = Material::preset("glass").unwrap();
    let t = stress_table(&p, StrainFormat::Table, &glass, &ReadOptions::default()).unwrap();
    // Isotropic: a normal strain gives (λ + 2μ, λ, λ) and a tensor shear strain 2μ, so
    // ‖M‖_F² = 3(λ + 2μ)² + 6λ² + 3(2μ)², and the RMS stress std is s ‖M‖_F / √6.
    let (e, nu): (f64, f64) = (72e9, 0.23);
    let (lam, mu) = (e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), e / (2.0 * (1.0 + nu)));
    let m2 = 3.0 * (lam + 2.0 * mu).powi(2) + 6.0 * lam * lam + 3.0 * (2.0 * mu).powi(2);
    let want = 1e-5 * (m2 / 6.0).sqrt();
    assert!((t.rows[0].stress_std.unwrap() - want).abs() < 1e-6 * want, "{:?} against {want}", t.rows[0].stress_std);
    assert_eq!(t.rows[1].stress_std, None);
    let out = p.with_file_name("stress.csv");
    write_stress_table(&out, &t).unwrap();
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(text.contains("grain,x,y,z,sxx,syy,szz,syz,sxz,sxy,std\n"), "{text}");
    assert!(text.contains("\n2,,,,0,0,0,0,0,0,\n"), "{text}");
}

/// The 3×3 SVDs behind every orientation and polar decomposition are nalgebra's fixed-size ones,
/// which are exact; its dynamic-size SVD is not (dimforge/nalgebra#1172: wrong singular values for
/// `[[1,2,2],[2,-1,-1],[2,1,-1]]` among others). This pins the fixed-size path: `R = nearest_rotation(m)`
/// is a rotation and `Rᵀm` is symmetric positive definite (the polar decomposition `m = R P`).
#[test]
fn nearest_rotation_is_the_polar_factor_to_round_off() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let mut cases = vec![Mat3::new(1.0, 2.0, 2.0, 2.0, -1.0, -1.0, 2.0, 1.0, -1.0)];
    for t in 0..20_000 {
        let axis = nalgebra::Vector3::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0));
        let eps = [1e-6, 1e-3, 0.3][t % 3];
        let e = Mat3::from_fn(|_, _| rng.random_range(-eps..eps));
        cases.push((Mat3::identity() + e) * nalgebra::Rotation3::new(axis).matrix());
    }
    for m in &cases {
        let r = nearest_rotation(m);
        let p = r.transpose() * m;
        assert!((r.transpose() * r - Mat3::identity()).amax() < 1e-14 && (r.determinant() - 1.0).abs() < 1e-14, "{m}: {r} is not a rotation");
        assert!((p - p.transpose()).amax() < 1e-13 * m.norm(), "{m}: Rᵀm = {p} is not symmetric");
        assert!(p.symmetric_eigenvalues().min() > 0.0, "{m}: Rᵀm = {p} is not positive definite");
    }
}

/// A `.map` cut short inside a grain's header (before or after its `#UBI:` line, before the
/// rows) loses that grain: an error naming the header's line, not 33 of 34 grains read. A
/// grain's header that is followed by the next grain's (its matrix deleted) is one too.
#[test]
fn a_map_cut_in_a_grain_header_is_refused() {
    let src = std::fs::read_to_string(fx("imaged11/CuAlBe_scan10.map")).unwrap();
    let o = cualbe_options(StrainMeasure::Biot);
    let whole = read_imaged11_map(&fx("imaged11/CuAlBe_scan10.map"), &o).unwrap().len();
    // The last grain's header starts at the last "#translation".
    let last = src.rfind("#translation").unwrap();
    let ubi = last + src[last..].find("#UBI:").unwrap();
    let first_row = ubi + src[ubi..].find('\n').unwrap() + 1;
    let after_translation = last + src[last..].find('\n').unwrap() + 6;
    for cut in [after_translation, ubi - 3, first_row] {
        let (_d, p) = temp_file("cut.map", &src[..cut]);
        let e = read_imaged11_map(&p, &o).unwrap_err();
        assert!(e.to_string().contains("without its UBI matrix") && e.to_string().contains("cut short"), "cut at {cut}: {e}");
    }
    // Cut right after a complete grain: the grains before it, read.
    let (_d, p) = temp_file("cut.map", &src[..last]);
    assert_eq!(read_imaged11_map(&p, &o).unwrap().len(), whole - 1);
    // The second-to-last grain's UBI rows deleted: its header runs into the next one's.
    let prev = src[..last].rfind("#UBI:").unwrap();
    let rows_end = prev + src[prev..].find("\n\n").unwrap();
    let spliced = format!("{}{}", &src[..prev], &src[rows_end..]);
    let (_d, p) = temp_file("spliced.map", &spliced);
    let e = read_imaged11_map(&p, &o).unwrap_err();
    // Named at the second header, with the line of the first.
    let second = spliced[..spliced.rfind("#translation").unwrap()].lines().count() + 1;
    assert!(e.to_string().contains("a second #translation") && e.line == Some(second), "{e} (second header on line {second})");
}

/// MIDAS columns are found by their names: GrainID need not be the first.
#[test]
fn midas_columns_in_another_order_read_the_same() {
    let src = std::fs::read_to_string(fx("midas/GrainsSim.csv")).unwrap();
    let header_line = src.lines().collect::<Vec<_>>().iter().rposition(|l| l.starts_with('%')).unwrap();
    // Swap the first two columns (GrainID, O11) of the header and of every row.
    let swapped: String = src
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if i < header_line {
                return format!("{l}\n");
            }
            let body = l.strip_prefix('%').unwrap_or(l);
            let mut f: Vec<&str> = body.split('\t').collect();
            f.swap(0, 1);
            format!("{}{}\n", if i == header_line { "%" } else { "" }, f.join("\t"))
        })
        .collect();
    let (_d, p) = temp_file("Grains.csv", &swapped);
    let a = read_midas(&fx("midas/GrainsSim.csv"), &ReadOptions::default()).unwrap();
    let b = read_midas(&p, &ReadOptions::default()).unwrap();
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!((x.id, x.position, x.strain, x.orientation, x.size), (y.id, y.position, y.strain, y.orientation, y.size));
    }
}

#[test]
fn a_position_beyond_the_coordinate_bound_or_a_malformed_radius_is_refused() {
    // HEXRD: t_vec_c x (column 6) of 1e300 mm: refused by read_strain, naming the grain.
    let src = fx("hexrd/ruby-multi-dexelas.grains.out");
    let (_d, p) = temp_file("grains.out", &edit_line(&src, 3, |l| l.replacen("1.9399107857596323e-02", "1e300", 1)));
    assert_eq!(read_hexrd(&p, &ReadOptions::default()).unwrap().iter().find(|g| g.id == 1).unwrap().position.x, 1e297);
    let e = read_strain(&p, StrainFormat::Hexrd, &ReadOptions::default()).unwrap_err();
    let s = e.to_string();
    assert_located(&e, &p, 3, "diffraction grain 1: its position x is 1e297 m");
    assert!(s.contains("length unit"), "{s}");
    // MIDAS: a GrainRadius (column 23) that is not a number is located like its other columns.
    let src = fx("midas/GrainsSim.csv");
    let (_d, p) = temp_file("Grains.csv", &edit_line(&src, 10, |l| {
        let mut f: Vec<String> = l.split('\t').map(String::from).collect();
        f[22] = "big".into();
        f.join("\t")
    }));
    assert_located(&read_midas(&p, &ReadOptions::default()).unwrap_err(), &p, 10, "column 'GrainRadius': 'big' is not a number");
}
