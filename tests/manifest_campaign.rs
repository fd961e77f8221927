//! The campaign manifest (issue 3): parsing, the pattern form, malformed keys with their lines,
//! a fixture campaign with one increment per strain format (HEXRD, ImageD11, MIDAS) whose files
//! are generated here from known strains and orientations in a rotated diffraction frame, the
//! HDF5 tables, and `check`.
//!
//! The fixture `tests/data/campaign-3dxrd/` is written by [`write_fixture`]; regenerate it with
//! `GRAINFORCE_REGENERATE=1 cargo test --test manifest_campaign`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use grainforce::campaign::check::{check, WarningKind};
use grainforce::campaign::load::load_increment;
use grainforce::campaign::manifest::{FabricSpec, Manifest, StressSpec};
use grainforce::constitutive::Material;
use grainforce::error::InputErrorKind;
use grainforce::fabric::h5tables::{read_h5_fabric, read_h5_stress, write_h5_tables};
use grainforce::fabric::{tables, Boundary, Dim, GrainId};
use grainforce::solve::Method;
use grainforce::strain::StrainFormat;
use grainforce::tensor::{Mat3, Stress, Vec3};
use grainforce::units::InputUnits;
use nalgebra::Rotation3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    if let Some(d) = p.parent() {
        std::fs::create_dir_all(d).unwrap();
    }
    std::fs::write(&p, text).unwrap();
    p
}

// ------------------------------------------------------------------ the issue's example

const ISSUE_EXAMPLE: &str = r#"[campaign]
name = "triax-07"
dimensions = 3
length_unit = "mm"        # of every position/length in the input files
stress_unit = "MPa"       # of stresses, stiffnesses and applied_stress
force_unit = "N"          # of forces and applied_load

[material]                # only needed where increments give strains (keys as in `grainforce stress`)
model = "crystal"
preset = "alpha-quartz"
crystal_frame = "hexrd"

[[boundary]]
name = "zmax"             # the name used in contacts.csv
normal = [0.0, 0.0, 1.0]  # outward
smooth = true
area = 20.5               # length_unit squared, optional

[[increment]]
id = 0
grains = "inc000/grains.csv"
contacts = "inc000/contacts.csv"
stress = "inc000/stress.csv"              # or: strain = "inc000/grains.out", strain_format = "hexrd"
volume = 1030.0                            # optional: specimen volume for ⟨σ⟩ (Eq. 11), length_unit³
applied_load = 812.0                       # optional, force_unit (load cell)
applied_stress = [[0,0,0],[0,0,0],[0,0,-2.1]]   # optional, stress_unit
boundary_force = { zmax = [0.0, 0.0, -812.0] }  # optional known totals, force_unit
"#;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * a.abs().max(b.abs())
}

#[test]
fn the_issue_example_verbatim() {
    let p = Path::new("/data/triax/campaign.toml");
    let m = Manifest::from_toml(p, ISSUE_EXAMPLE).unwrap();
    assert_eq!(m.name, "triax-07");
    assert_eq!(m.dim, Dim::Three);
    assert_eq!(m.material.as_ref().unwrap().preset, Some("alpha-quartz"));
    assert_eq!(m.boundaries.len(), 1);
    assert!(close(m.boundaries[0].area.unwrap(), 20.5e-6));
    assert!(m.boundaries[0].smooth);
    assert_eq!(m.solver.method, Method::LeastSquares);
    let inc = &m.increments[0];
    assert_eq!(inc.id, 0);
    assert_eq!(inc.line, Some(19));
    assert_eq!(inc.line_of("stress"), Some(23));
    assert_eq!(
        inc.fabric,
        FabricSpec::Tables { grains: PathBuf::from("/data/triax/inc000/grains.csv"), contacts: PathBuf::from("/data/triax/inc000/contacts.csv") }
    );
    assert_eq!(inc.stress, StressSpec::Table(PathBuf::from("/data/triax/inc000/stress.csv")));
    assert!(close(inc.volume.unwrap(), 1030.0e-9));
    assert_eq!(inc.applied_load, Some(812.0));
    let s = inc.applied_stress.unwrap();
    assert!(close(s[(2, 2)], -2.1e6) && s[(0, 0)] == 0.0);
    assert_eq!(inc.boundary_force, vec![("zmax".to_string(), Vec3::new(0.0, 0.0, -812.0))]);
}

// ------------------------------------------------------------------ pattern form

const HEAD: &str = "[campaign]\nname = \"p\"\ndimensions = 3\nlength_unit = \"um\"\nstress_unit = \"kPa\"\nforce_unit = \"mN\"\n";

#[test]
fn pattern_form_expands_ranges_and_lists() {
    let text = format!(
        "{HEAD}\n[[increments]]\nids = \"0..=2\"\ngrains = \"scan_{{id:03}}/grains.csv\"\ncontacts = \"scan_{{id:03}}/contacts.csv\"\nstress = \"scan_{{id}}/stress.csv\"\nvolume = 2.0\n\n[[increments]]\nids = [10, 20]\nfabric = \"h5/{{id:04}}.h5\"\n\n[[increments]]\nids = \"30..40:5\"\nfabric = \"f{{id}}.h5\"\n"
    );
    let m = Manifest::from_toml(Path::new("c/campaign.toml"), &text).unwrap();
    let ids: Vec<i64> = m.increments.iter().map(|i| i.id).collect();
    assert_eq!(ids, vec![0, 1, 2, 10, 20, 30, 35, 40], "both ends of a range included");
    match &m.increments[2].fabric {
        FabricSpec::Tables { grains, .. } => assert_eq!(grains, &PathBuf::from("c/scan_002/grains.csv")),
        f => panic!("{f:?}"),
    }
    assert_eq!(m.increments[2].stress, StressSpec::Table(PathBuf::from("c/scan_2/stress.csv")));
    assert!(close(m.increments[1].volume.unwrap(), 2.0e-18));
    assert_eq!(m.increments[4].fabric, FabricSpec::Hdf5 { path: PathBuf::from("c/h5/0020.h5") });
    assert_eq!(m.increments[3].line, Some(15));

    // An explicit increment colliding with a pattern's id.
    let dup = format!("{HEAD}\n[[increment]]\nid = 1\nfabric = \"a.h5\"\n\n[[increments]]\nids = \"0..=3\"\nfabric = \"f{{id}}.h5\"\n");
    let e = Manifest::from_toml(Path::new("c.toml"), &dup).unwrap_err();
    assert_eq!(e.kind, InputErrorKind::Duplicate);
    assert_eq!(e.line, Some(13), "{e}");
    assert!(e.to_string().contains("increment 1 appears twice (first on line 9)"), "{e}");

    // 2D: boundary normals, boundary forces and applied stresses have 2 components.
    let two = "[campaign]\nname = \"d\"\ndimensions = 2\nlength_unit = \"m\"\nstress_unit = \"Pa\"\nforce_unit = \"N\"\nthickness = 0.01\n\n[[boundary]]\nname = \"top\"\nnormal = [0, 1]\n\n[[increment]]\nid = 0\nfabric = \"f.h5\"\napplied_stress = [[1, 0], [0, 2]]\nboundary_force = { top = [0, -1] }\n";
    let m = Manifest::from_toml(Path::new("d.toml"), two).unwrap();
    assert_eq!(m.dim, Dim::Two);
    assert_eq!(m.thickness, Some(0.01));
    assert_eq!(m.increments[0].applied_stress.unwrap()[(1, 1)], 2.0);
    assert_eq!(m.increments[0].boundary_force[0].1, Vec3::new(0.0, -1.0, 0.0));
    for (from, to, line, needle) in [
        ("normal = [0, 1]", "normal = [0, 0, 1]", 11, "3 components, expected 2"),
        ("[[1, 0], [0, 2]]", "[[1, 0, 0], [0, 2, 0], [0, 0, 0]]", 16, "3×3, expected 2×2"),
        ("top = [0, -1]", "top = [0, -1, 0]", 17, "3 components, expected 2"),
    ] {
        let e = Manifest::from_toml(Path::new("d.toml"), &two.replacen(from, to, 1)).unwrap_err();
        assert!(e.to_string().contains(needle), "{e}");
        assert_eq!(e.line, Some(line), "{e}");
    }
}

// ------------------------------------------------------------------ malformed keys

/// A valid manifest exercising every table; each case below breaks one key.
const FULL: &str = r#"[campaign]
name = "full"
dimensions = 3
length_unit = "mm"
stress_unit = "MPa"
force_unit = "N"
strain_std = 1e-5

[material]
preset = "silicon"

[[boundary]]
name = "zmax"
normal = [0.0, 0.0, 1.0]
smooth = true

[solver]
method = "conic"
friction = 0.5
tikhonov = 1e-6

[diagnostics]
flag_outliers = true
outlier_threshold = 3.0

[quality]
min_completeness = 0.8
max_chi2 = 0.01
min_npks = 20

[matching]
tolerance = 0.05
use_size = false
frame_transform = { rotation_vector_deg = [0.0, 0.0, 90.0], translation = [1.0, 0.0, 0.0] }

[[increment]]
id = 0
grains = "g.csv"
contacts = "c.csv"
strain = "grains.out"
strain_format = "hexrd"
volume = 10.0
boundary_force = { zmax = [0.0, 0.0, -1.0] }

[[increment]]
id = 1
labels = "labels.h5"
labels_dataset = "/labels"
voxel_size = "6.5um"
origin = [0.0, 0.0, 0.0]
stress = "s.csv"
"#;

#[test]
fn full_manifest_reads() {
    let m = Manifest::from_toml(Path::new("full.toml"), FULL).unwrap();
    assert_eq!(m.solver.method, Method::Conic { friction: Some(0.5) });
    assert_eq!(m.solver.tikhonov, 1e-6);
    assert!(m.diagnostics.flag_outliers && m.diagnostics.outlier_threshold == Some(3.0));
    assert_eq!(m.quality.min_npks, Some(20));
    assert!(close(m.matching.params.tolerance, 5e-5));
    assert_eq!(m.strain_std, Some(1e-5));
    assert!(matches!(m.increments[0].stress, StressSpec::Strain { format: StrainFormat::Hexrd, .. }));
    match &m.increments[1].fabric {
        FabricSpec::Volume { dataset, voxel_size, area_correction, .. } => {
            assert_eq!(dataset.as_deref(), Some("/labels"));
            assert!(close(*voxel_size, 6.5e-6));
            assert!(*area_correction, "on by default");
        }
        f => panic!("{f:?}"),
    }
    // `area_correction = false` turns the curvature correction of the contact areas off.
    let off = FULL.replacen("voxel_size = \"6.5um\"\n", "voxel_size = \"6.5um\"\narea_correction = false\n", 1);
    let m = Manifest::from_toml(Path::new("full.toml"), &off).unwrap();
    assert!(matches!(m.increments[1].fabric, FabricSpec::Volume { area_correction: false, .. }));
}

#[test]
fn every_malformed_key_is_located() {
    // (text to replace, replacement, expected line, part of the message)
    let cases: &[(&str, &str, usize, &str)] = &[
        ("dimensions = 3", "dimensions = 4", 3, "expected 2 or 3"),
        ("dimensions = 3", "dimensions = \"3\"", 3, "invalid type"),
        ("length_unit = \"mm\"", "length_unit = \"inch\"", 4, "unknown length unit 'inch'"),
        ("stress_unit = \"MPa\"\n", "", 1, "stress_unit is required"),
        ("force_unit = \"N\"", "force_unit = \"lbf\"", 6, "unknown force unit"),
        ("strain_std = 1e-5", "strain_std = -1e-5", 7, "must be positive"),
        ("strain_std = 1e-5", "strain_sd = 1e-5", 7, "unknown field `strain_sd`"),
        ("strain_std = 1e-5", "strain_std = 1e-5\nthickness = 1.0", 8, "2D campaign"),
        ("preset = \"silicon\"", "preset = \"unobtainium\"", 10, "unknown preset"),
        ("preset = \"silicon\"", "preset = \"silicon\"\nyoungs_modulus = 3.0", 11, "cannot be combined"),
        ("normal = [0.0, 0.0, 1.0]", "normal = [0.0, 1.0]", 14, "expected 3"),
        ("normal = [0.0, 0.0, 1.0]", "normal = [0.0, 0.0, 2.0]", 14, "length 2"),
        ("smooth = true\n\n[solver]", "smooth = true\nsmoth = 1\n\n[solver]", 16, "unknown field `smoth`"),
        ("method = \"conic\"", "method = \"simplex\"", 18, "unknown method 'simplex'"),
        ("method = \"conic\"", "method = \"lsq\"", 19, "friction applies to method = \"conic\""),
        ("outlier_threshold = 3.0", "outlier_threshold = 0.0", 24, "must be positive"),
        ("min_completeness = 0.8", "min_completeness = 80", 27, "between 0 and 1"),
        ("min_npks = 20", "min_npks = -2", 29, "a count"),
        ("tolerance = 0.05", "tolerance = -0.05", 32, "must be positive"),
        ("[0.0, 0.0, 90.0], translation = [1.0, 0.0, 0.0]", "[0.0, 0.0, 90.0] ", 34, "missing `translation"),
        ("rotation_vector_deg = [0.0, 0.0, 90.0]", "rotation = [[1,0,0],[0,1,0],[0,0,-1]]", 34, "reflection"),
        ("id = 0\n", "", 36, "no `id`"),
        ("grains = \"g.csv\"\n", "", 38, "gives contacts"),
        ("strain_format = \"hexrd\"", "strain_format = \"xrd\"", 41, "unknown strain format 'xrd'"),
        ("strain_format = \"hexrd\"\n", "", 40, "strain needs strain_format"),
        ("volume = 10.0", "volume = 0.0", 42, "must be positive"),
        ("zmax = [0.0, 0.0, -1.0]", "zmin = [0.0, 0.0, -1.0]", 43, "not a declared [[boundary]] (declared: zmax)"),
        ("zmax = [0.0, 0.0, -1.0]", "zmax = [0.0, -1.0]", 43, "2 components, expected 3"),
        ("volume = 10.0", "volume = 10.0\napplied_stress = [[1, 0], [0, 1]]", 43, "2×2, expected 3×3"),
        ("volume = 10.0", "volume = 10.0\napplied_stress = [[1, 2, 0], [0, 1, 0], [0, 0, 1]]", 43, "not symmetric"),
        ("id = 1", "id = 0", 46, "increment 0 appears twice (first on line 37)"),
        ("voxel_size = \"6.5um\"", "voxel_size = \"6.5 furlong\"", 49, "cannot read the length"),
        ("voxel_size = \"6.5um\"\n", "", 47, "needs voxel_size"),
        ("stress = \"s.csv\"", "stress = \"s.csv\"\nstrain = \"x.out\"", 52, "not both"),
        ("[[increment]]\nid = 1", "[[increment]]\nid = 1\nids = [2]", 47, "belongs in a pattern"),
    ];
    for (from, to, line, needle) in cases {
        assert!(FULL.contains(from), "case text '{from}' not in the manifest");
        let text = FULL.replacen(from, to, 1);
        let e = match Manifest::from_toml(Path::new("full.toml"), &text) {
            Ok(_) => panic!("'{from}' → '{to}' was accepted"),
            Err(e) => e,
        };
        let msg = e.to_string();
        assert!(msg.starts_with("full.toml:"), "{msg}");
        assert!(msg.contains(needle), "'{from}' → '{to}': message '{msg}' lacks '{needle}'");
        assert_eq!(e.line, Some(*line), "'{from}' → '{to}': {msg}");
    }
    // Strains without a material, tolerance or transform.
    for (from, needle) in [
        ("[material]\npreset = \"silicon\"\n", "a [material] table is needed"),
        ("tolerance = 0.05\n", "set [matching] tolerance"),
        ("frame_transform = { rotation_vector_deg = [0.0, 0.0, 90.0], translation = [1.0, 0.0, 0.0] }\n", "set [matching] frame_transform"),
    ] {
        let e = Manifest::from_toml(Path::new("full.toml"), &FULL.replacen(from, "", 1)).unwrap_err();
        assert!(e.to_string().contains(needle), "{e}");
        assert_eq!(e.column.as_deref(), Some("strain"), "{e}");
        assert!(e.line.is_some(), "{e}");
    }
}

// ------------------------------------------------------------------ the fixture campaign

/// The fixture's directory.
fn fixture_dir() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/campaign-3dxrd"))
}

/// The true diffraction → CT transform of the fixture (mm).
fn truth_transform() -> (Mat3, Vec3) {
    let r = Rotation3::new(Vec3::new(10.0, -20.0, 30.0) * (std::f64::consts::PI / 180.0)).into_inner();
    (r, Vec3::new(0.5, -0.25, 1.0))
}

/// One generated grain: CT centroid (mm), and per increment the diffraction strain (dif frame)
/// and orientation (crystal → dif sample).
struct Gen {
    centroids: Vec<Vec3>,
    strain: Vec<Vec<Mat3>>,
    orient: Vec<Vec<Mat3>>,
}

const NX: usize = 3;
const NY: usize = 3;
const NZ: usize = 2;

fn generate() -> Gen {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let mut centroids = Vec::new();
    for k in 0..NZ {
        for j in 0..NY {
            for i in 0..NX {
                let jit = Vec3::new(rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1));
                centroids.push(Vec3::new(i as f64, j as f64, k as f64) + jit);
            }
        }
    }
    let n = centroids.len();
    let mut strain = vec![Vec::new(); 3];
    let mut orient = vec![Vec::new(); 3];
    for inc in 0..3 {
        for _ in 0..n {
            let v: [f64; 6] = std::array::from_fn(|_| rng.random_range(-2e-4..2e-4));
            strain[inc].push(grainforce::tensor::sym_from_voigt(v));
            let w = Vec3::new(rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5));
            orient[inc].push(Rotation3::new(w).into_inner());
        }
    }
    Gen { centroids, strain, orient }
}

fn f(x: f64) -> String {
    format!("{x:?}")
}

/// The fixture's manifest.
const FIXTURE_MANIFEST: &str = r#"# A campaign of 3 increments, one per 3DXRD format, on an 18-grain fabric; generated (with the
# truth it is checked against) by tests/manifest_campaign.rs. Diffraction frame → CT frame:
# rotation vector (10, -20, 30)°, translation (0.5, -0.25, 1.0) mm.
[campaign]
name = "three-formats"
dimensions = 3
length_unit = "mm"
stress_unit = "MPa"
force_unit = "N"
strain_std = 1e-5

[material]
preset = "silicon"

[[boundary]]
name = "zmin"
normal = [0.0, 0.0, -1.0]
smooth = true

[[boundary]]
name = "zmax"
normal = [0.0, 0.0, 1.0]
smooth = true
area = 9.0

[quality]
min_completeness = 0.5
min_npks = 10

[matching]
tolerance = 0.2
frame_transform = { rotation_vector_deg = [10.0, -20.0, 30.0], translation = [0.5, -0.25, 1.0] }

[[increment]]
id = 0
grains = "fabric/grains.csv"
contacts = "fabric/contacts.csv"
strain = "inc000/grains.out"
strain_format = "hexrd"
volume = 18.0
applied_load = 100.0
boundary_force = { zmax = [0.0, 0.0, -100.0], zmin = [0.0, 0.0, 100.0] }

[[increment]]
id = 1
grains = "fabric/grains.csv"
contacts = "fabric/contacts.csv"
strain = "inc001/grains.map"
strain_format = "imaged11"

[[increment]]
id = 2
grains = "fabric/grains.csv"
contacts = "fabric/contacts.csv"
strain = "inc002/Grains.csv"
strain_format = "midas"
# Fitted from a start 1-2° and 30 µm off.
frame_transform = { fit = true, rotation_vector_deg = [11.0, -19.0, 31.0], translation = [0.52, -0.27, 1.01] }
"#;

/// The grain index left out of the MIDAS file, rejected in HEXRD (completeness) and ImageD11 (npks).
const MIDAS_MISSING: usize = 4;
const HEXRD_REJECTED: usize = 7;
const IMAGED11_REJECTED: usize = 11;

/// Writes the fixture campaign into `dir`.
fn write_fixture(dir: &Path) {
    let g = generate();
    let (r, t) = truth_transform();
    let n = g.centroids.len();
    // Fabric: the jittered grid, face neighbours in contact at the midpoint, and each bottom
    // (top) grain on the zmin (zmax) platen.
    let mut grains = String::from("grain,x,y,z,volume\n");
    for (i, c) in g.centroids.iter().enumerate() {
        grains += &format!("{},{},{},{},0.4\n", i + 1, f(c.x), f(c.y), f(c.z));
    }
    let mut contacts = String::from("contact,grain_a,grain_b,x,y,z\n");
    let idx = |i: usize, j: usize, k: usize| i + NX * (j + NY * k);
    let mut cid = 0;
    for k in 0..NZ {
        for j in 0..NY {
            for i in 0..NX {
                let a = idx(i, j, k);
                for (di, dj, dk) in [(1, 0, 0), (0, 1, 0), (0, 0, 1)] {
                    let (ii, jj, kk) = (i + di, j + dj, k + dk);
                    if ii < NX && jj < NY && kk < NZ {
                        let b = idx(ii, jj, kk);
                        let p = (g.centroids[a] + g.centroids[b]) * 0.5;
                        cid += 1;
                        contacts += &format!("{cid},{},{},{},{},{}\n", a + 1, b + 1, f(p.x), f(p.y), f(p.z));
                    }
                }
                if k == 0 || k == NZ - 1 {
                    let (name, z) = if k == 0 { ("zmin", -0.5) } else { ("zmax", NZ as f64 - 0.5) };
                    let c = g.centroids[a];
                    cid += 1;
                    contacts += &format!("{cid},{},{name},{},{},{}\n", a + 1, f(c.x), f(c.y), f(z));
                }
            }
        }
    }
    write(dir, "campaign.toml", FIXTURE_MANIFEST);
    write(dir, "fabric/grains.csv", &grains);
    write(dir, "fabric/contacts.csv", &contacts);
    // Diffraction positions: x_dif = Rᵀ (x_ct − t), mm.
    let dif_pos: Vec<Vec3> = g.centroids.iter().map(|c| r.transpose() * (c - t)).collect();

    // HEXRD grains.out: ln V and V⁻¹ of V = I + ε (Biot), exp_map_c of U; plus one grain far from
    // every CT grain.
    let mut hx = String::from("# grain ID\tcompleteness\tchi^2\texp_map_c[0]\texp_map_c[1]\texp_map_c[2]\tt_vec_c[0]\tt_vec_c[1]\tt_vec_c[2]\tinv(V_s)[0,0]\tinv(V_s)[1,1]\tinv(V_s)[2,2]\tinv(V_s)[1,2]*sqrt(2)\tinv(V_s)[0,2]*sqrt(2)\tinv(V_s)[0,1]*sqrt(2)\tln(V_s)[0,0]\tln(V_s)[1,1]\tln(V_s)[2,2]\tln(V_s)[1,2]\tln(V_s)[0,2]\tln(V_s)[0,1]\n");
    let hexrd_row = |id: usize, compl: f64, pos: &Vec3, eps: &Mat3, u: &Mat3| -> String {
        let v = Mat3::identity() + eps;
        let ln_v = grainforce::constitutive::spectral(&v, f64::ln);
        let inv_v = v.try_inverse().unwrap();
        let w = Rotation3::from_matrix(u).scaled_axis();
        let s2 = std::f64::consts::SQRT_2;
        let vals = [
            compl,
            1e-3,
            w.x,
            w.y,
            w.z,
            pos.x,
            pos.y,
            pos.z,
            inv_v[(0, 0)],
            inv_v[(1, 1)],
            inv_v[(2, 2)],
            inv_v[(1, 2)] * s2,
            inv_v[(0, 2)] * s2,
            inv_v[(0, 1)] * s2,
            ln_v[(0, 0)],
            ln_v[(1, 1)],
            ln_v[(2, 2)],
            ln_v[(1, 2)],
            ln_v[(0, 2)],
            ln_v[(0, 1)],
        ];
        format!("{id}\t{}\n", vals.iter().map(|x| f(*x)).collect::<Vec<_>>().join("\t"))
    };
    for i in 0..n {
        let compl = if i == HEXRD_REJECTED { 0.3 } else { 0.95 };
        hx += &hexrd_row(100 + i, compl, &dif_pos[i], &g.strain[0][i], &g.orient[0][i]);
    }
    hx += &hexrd_row(999, 0.9, &Vec3::new(40.0, 40.0, 40.0), &Mat3::zeros(), &Mat3::identity());
    write(dir, "inc000/grains.out", &hx);

    // ImageD11 .map: UBI = a Uᵀ V (rows: the real-space a, b, c in the sample frame, Å),
    // translation in mm (the declared length unit), npks.
    let a = 5.4310;
    let mut map = String::new();
    for i in 0..n {
        let v = Mat3::identity() + g.strain[1][i];
        let ubi = g.orient[1][i].transpose() * v * a;
        let npks = if i == IMAGED11_REJECTED { 5 } else { 120 };
        map += &format!("#translation: {} {} {}\n#npks {npks}\n#UBI:\n", f(dif_pos[i].x), f(dif_pos[i].y), f(dif_pos[i].z));
        for row in 0..3 {
            map += &format!("{} {} {}\n", f(ubi[(row, 0)]), f(ubi[(row, 1)]), f(ubi[(row, 2)]));
        }
        map += "\n";
    }
    write(dir, "inc001/grains.map", &map);

    // MIDAS Grains.csv: O (row-major), X Y Z in µm, eKen × 10⁶; one grain missing.
    let mut names = vec!["GrainID".to_string()];
    names.extend(["O11", "O12", "O13", "O21", "O22", "O23", "O31", "O32", "O33", "X", "Y", "Z"].map(String::from));
    names.extend(["eKen11", "eKen12", "eKen13", "eKen21", "eKen22", "eKen23", "eKen31", "eKen32", "eKen33", "Confidence"].map(String::from));
    let mut md = format!("%NumGrains {}\n%{}\t\n", n - 1, names.join("\t"));
    for i in (0..n).filter(|&i| i != MIDAS_MISSING) {
        let u = &g.orient[2][i];
        let e = &g.strain[2][i];
        let mut vals: Vec<String> = vec![(200 + i).to_string()];
        vals.extend((0..9).map(|k| f(u[(k / 3, k % 3)])));
        vals.extend((0..3).map(|k| f(dif_pos[i][k] * 1e3)));
        vals.extend((0..9).map(|k| f(e[(k / 3, k % 3)] * 1e6)));
        vals.push("0.9".into());
        md += &format!("{}\t\n", vals.join("\t"));
    }
    write(dir, "inc002/Grains.csv", &md);
}

/// The truth: `σ_ct = C(ε_ct, U_ct)` with the strain and orientation rotated into the CT frame
/// (`ε_ct = R ε Rᵀ`, `U_ct = R U`) — a different route from the loader's `R σ_dif Rᵀ`.
fn truth_stress(material: &Material, eps: &Mat3, u: &Mat3) -> Mat3 {
    let (r, _) = truth_transform();
    material.stress(&(r * eps * r.transpose()), Some(&(r * u))).unwrap().0
}

fn ensure_fixture() -> PathBuf {
    let dir = fixture_dir();
    if std::env::var("GRAINFORCE_REGENERATE").is_ok() || !dir.join("campaign.toml").exists() {
        write_fixture(&dir);
    }
    dir
}

#[test]
fn fixture_campaign_loads_the_true_stresses_in_the_ct_frame() {
    let dir = ensure_fixture();
    let m = Manifest::read(&dir.join("campaign.toml")).unwrap();
    assert_eq!(m.increments.len(), 3);
    let material = m.material.clone().unwrap();
    let g = generate();
    let n = g.centroids.len();
    let (r, t) = truth_transform();
    for (k, inc) in m.increments.iter().enumerate() {
        let li = load_increment(&m, inc).unwrap();
        assert_eq!(li.fabric.grains.len(), n);
        let unmeasured = [HEXRD_REJECTED, IMAGED11_REJECTED, MIDAS_MISSING][k];
        let mut worst: f64 = 0.0;
        for i in 0..n {
            let got = li.stresses.stress[i];
            if i == unmeasured {
                assert!(got.is_none(), "increment {k}: grain {} should be unmeasured", i + 1);
                continue;
            }
            let truth = truth_stress(&material, &g.strain[k][i], &g.orient[k][i]);
            let got = got.unwrap_or_else(|| panic!("increment {k}: grain {} unmeasured", i + 1)).0;
            worst = worst.max((got - truth).amax() / truth.amax());
            // The RMS of the stress components' stds for the grain's orientation (the file's
            // rounded one in the tool), in the CT frame, and the shape of their covariance.
            let cov = material.stress_noise_covariance(Some(&g.orient[k][i]), &r).unwrap();
            let std_expected = 1e-5 * (cov.trace() / 6.0).sqrt();
            let sd = li.stresses.std[i].expect("a std");
            assert!((sd - std_expected).abs() <= 1e-6 * std_expected, "increment {k} grain {}: std {sd} against {std_expected}", i + 1);
            let shape = li.stresses.shape(i).expect("a noise shape");
            assert!((shape - cov / (cov.trace() / 6.0)).amax() < 1e-5, "increment {k} grain {}: noise shape", i + 1);
            assert!((shape.trace() - 6.0).abs() < 1e-12);
        }
        assert!(worst < 1e-9, "increment {k}: worst relative stress error {worst:e}");
        let mo = li.report.matching.as_ref().unwrap();
        assert_eq!(mo.unmatched_ct, vec![GrainId(unmeasured as i64 + 1)], "increment {k}");
        assert!(mo.ambiguous.is_empty());
        // The rotation matters: without it the stresses would be those of the diffraction frame.
        let i0 = (unmeasured + 1) % n;
        let dif_frame = material.stress(&g.strain[k][i0], Some(&g.orient[k][i0])).unwrap().0;
        assert!((li.stresses.stress[i0].unwrap().0 - dif_frame).amax() > 1e-2 * dif_frame.amax());
        match k {
            0 => {
                assert_eq!(mo.unmatched_dif, vec![999]);
                assert_eq!(li.report.rejected, vec![(100 + HEXRD_REJECTED as i64, "completeness 0.3 < 0.5".to_string())]);
                let zmax = li.fabric.boundaries.iter().find(|b| b.name == "zmax").unwrap();
                assert_eq!(zmax.total_force, Some(Vec3::new(0.0, 0.0, -100.0)));
            }
            1 => {
                assert_eq!(li.report.rejected.len(), 1);
                assert_eq!(li.report.rejected[0].0, IMAGED11_REJECTED as i64);
            }
            _ => {
                let fit = mo.fit.as_ref().expect("fitted");
                assert!(fit.residual_rms < 1e-12, "{}", fit.residual_rms);
                assert!((mo.transform.rotation - r).amax() < 1e-10);
                assert!((mo.transform.translation - t * 1e-3).amax() < 1e-13);
            }
        }
    }
}

/// Matching by size: MIDAS's `GrainRadius` (µm) against the CT grains' equivalent radii
/// (0.4 mm³: 457 µm). Radii within `size_tolerance` pair as without sizes; a third of the size
/// pairs none, and says how many candidates its size rejected.
#[test]
fn use_size_compares_midas_grain_radii_with_ct_sizes() {
    let d = tempfile::tempdir().unwrap();
    write_fixture(d.path());
    let md = std::fs::read_to_string(d.path().join("inc002/Grains.csv")).unwrap();
    let with_radius = |r_um: f64| -> String {
        md.lines()
            .map(|l| {
                if l.starts_with("%GrainID") {
                    format!("{}\tGrainRadius\t\n", l.trim_end())
                } else if l.starts_with('%') {
                    format!("{l}\n")
                } else {
                    format!("{}\t{r_um}\t\n", l.trim_end())
                }
            })
            .collect()
    };
    let manifest = std::fs::read_to_string(d.path().join("campaign.toml")).unwrap().replace("[matching]\n", "[matching]\nuse_size = true\nsize_tolerance = 0.3\n");
    let mp = write(d.path(), "campaign.toml", &manifest);
    let m = Manifest::read(&mp).unwrap();
    let r_ct = (3.0 * 0.4 / (4.0 * std::f64::consts::PI)).cbrt() * 1e3;
    for (r_um, pairs) in [(r_ct * 1.1, 17), (r_ct / 3.0, 0)] {
        write(d.path(), "inc002/Grains.csv", &with_radius(r_um));
        let li = load_increment(&m, &m.increments[2]).unwrap();
        let mo = li.report.matching.as_ref().unwrap();
        assert_eq!(mo.pairs, pairs, "GrainRadius {r_um} µm against {r_ct} µm");
        if pairs == 0 {
            assert!(mo.report.size_rejected > 0, "{:?}", mo.report.size_rejected);
        }
    }
}

/// An ImageD11 map without `#translation` lines gives no positions, and its grain numbers (the
/// order in the file) are not CT labels: an error, not a pairing by number.
#[test]
fn imaged11_grains_without_positions_are_not_paired_by_number() {
    let d = tempfile::tempdir().unwrap();
    write_fixture(d.path());
    let map = std::fs::read_to_string(d.path().join("inc001/grains.map")).unwrap();
    let stripped: String = map.lines().filter(|l| !l.starts_with("#translation")).map(|l| format!("{l}\n")).collect();
    assert_ne!(stripped, map);
    write(d.path(), "inc001/grains.map", &stripped);
    let m = Manifest::read(&d.path().join("campaign.toml")).unwrap();
    let e = load_increment(&m, &m.increments[1]).unwrap_err();
    assert!(e.to_string().contains("no #translation lines") && e.to_string().contains("3DXRD grain ids are not CT labels"), "{e}");
    assert_eq!(e.column.as_deref(), Some("strain"), "{e}");
}

#[test]
fn check_validates_the_fixture_campaign() {
    let dir = ensure_fixture();
    let rep = check(&dir.join("campaign.toml")).unwrap();
    let text = rep.render();
    assert_eq!(rep.exit_code(), 0, "{text}");
    assert_eq!(rep.increments.len(), 3);
    let st = rep.increments[0].result.as_ref().unwrap();
    assert_eq!(st.counts.grains, 18);
    assert_eq!(st.counts.measured, 17);
    assert_eq!(st.counts.contacts, 33 + 18);
    assert_eq!(st.counts.boundary_contacts, 18);
    assert_eq!(st.counts.rattlers, 0);
    assert!(st.few_contacts.is_empty());
    let kinds: Vec<WarningKind> = st.warnings.iter().map(|w| w.kind).collect();
    assert_eq!(kinds, vec![WarningKind::UnmatchedDiffraction, WarningKind::UnmeasuredCt, WarningKind::Rejected], "{text}");
    assert_eq!(st.volume.unwrap().1, "given");
    for needle in ["increment 0 (line 34): ok", "hexrd strain file", "17 pairs by position", "unmatched diffraction grains: 999", "2.83 (uniqueness bound N_sd+1 = 4)", "fitted: residual RMS", "3 increments, 3 ok, 0 with errors"] {
        assert!(text.contains(needle), "'{needle}' not in\n{text}");
    }
}

// ------------------------------------------------------------------ errors at load

#[test]
fn missing_and_bad_files_are_named_with_the_manifest_line() {
    let d = tempfile::tempdir().unwrap();
    write_fixture(d.path());
    let mp = d.path().join("campaign.toml");
    std::fs::remove_file(d.path().join("inc001/grains.map")).unwrap();
    // Increment 2: a bad row in the contacts table.
    let text = FIXTURE_MANIFEST.replacen("contacts = \"fabric/contacts.csv\"\nstrain = \"inc002", "contacts = \"fabric/bad.csv\"\nstrain = \"inc002", 1);
    std::fs::write(&mp, &text).unwrap();
    write(d.path(), "fabric/bad.csv", "contact,grain_a,grain_b,x,y,z\n1,1,2,0,0,0\n2,1,77,0,0,0\n");
    let rep = check(&mp).unwrap();
    assert_eq!(rep.exit_code(), 1);
    assert!(rep.increments[0].result.is_ok());
    let e1 = rep.increments[1].result.as_ref().unwrap_err();
    assert_eq!(e1.file, mp);
    assert_eq!(e1.line, Some(48), "{e1}");
    assert_eq!(e1.kind, InputErrorKind::Io);
    assert!(e1.to_string().contains("strain file") && e1.to_string().contains("inc001/grains.map does not exist"), "{e1}");
    let e2 = rep.increments[2].result.as_ref().unwrap_err();
    assert!(e2.file.ends_with("fabric/bad.csv"), "{e2}");
    assert_eq!(e2.line, Some(3), "{e2}");
    assert!(e2.to_string().contains("grain 77"), "{e2}");
    let text = rep.render();
    assert!(text.contains("3 increments, 1 ok, 2 with errors"), "{text}");
    // An unreadable manifest is the error of check itself.
    std::fs::write(&mp, "[campaign]\nname = 3\n").unwrap();
    let e = check(&mp).unwrap_err();
    assert_eq!(e.line, Some(2), "{e}");
    // A labelled volume that is not an image is rejected naming the file.
    let vol = FIXTURE_MANIFEST.replacen("grains = \"fabric/grains.csv\"\ncontacts = \"fabric/contacts.csv\"\nstrain = \"inc001", "labels = \"fabric/grains.csv\"\nvoxel_size = \"6.5um\"\nstrain = \"inc001", 1);
    std::fs::write(&mp, &vol).unwrap();
    std::fs::write(d.path().join("inc001/grains.map"), "").unwrap();
    let rep = check(&mp).unwrap();
    let e = rep.increments[1].result.as_ref().unwrap_err();
    assert!(e.file.ends_with("fabric/grains.csv"), "{e}");
}

// ------------------------------------------------------------------ HDF5 tables

/// Held while a child process is spawned and while an HDF5 file of this process is open for
/// writing. HDF5 opens files without `O_CLOEXEC` and locks them with `flock`: a child spawned by
/// another test meanwhile inherits the descriptor and keeps the lock, and the next `H5Fopen` of the
/// file fails with "unable to lock file, errno = 11" (seen once in CI, session 21; as in
/// tests/volume_files.rs).
static CHILD_OR_HDF5: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn child_or_hdf5() -> std::sync::MutexGuard<'static, ()> {
    CHILD_OR_HDF5.lock().unwrap_or_else(|e| e.into_inner())
}

/// `cmd.output()`, spawned while no HDF5 file of this process is open for writing.
fn output_serial(cmd: &mut std::process::Command) -> std::process::Output {
    let _g = child_or_hdf5();
    cmd.output().unwrap()
}

#[test]
fn hdf5_tables_round_trip_and_locate_errors() {
    let _serial = child_or_hdf5();
    let dir = ensure_fixture();
    let units = InputUnits { length: grainforce::units::LengthUnit::Mm, ..InputUnits::default() };
    let bounds = vec![
        Boundary { name: "zmin".into(), normal: -Vec3::z(), smooth: true, total_force: None, area: None },
        Boundary { name: "zmax".into(), normal: Vec3::z(), smooth: false, total_force: Some(Vec3::new(0.0, 0.0, -1.0)), area: Some(2.0) },
    ];
    let (mut fabric, _) =
        tables::read_increment(&dir.join("fabric/grains.csv"), &dir.join("fabric/contacts.csv"), None, bounds.clone(), Path::new("b"), Dim::Three, &units).unwrap();
    // Exercise the optional columns: a normal, an area and a prescribed component on some contacts.
    fabric.contacts[0].normal = Some(Vec3::x());
    fabric.contacts[1].area = Some(1e-8);
    fabric.contacts[2].prescribed = [Some(1.5), None, None];
    let n = fabric.grains.len();
    let stresses = grainforce::fabric::GrainStresses {
        stress: (0..n).map(|i| (i % 3 != 0).then(|| Stress::from_voigt([i as f64, -1.0, 2.0, 0.5, -0.25, 3.0]))).collect(),
        std: (0..n).map(|i| (i % 2 == 0).then_some(1e3)).collect(),
        noise_shape: vec![None; n],
    };
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("fabric.h5");
    write_h5_tables(&p, &fabric, Some(&stresses)).unwrap();
    let si = InputUnits::default();
    let back = read_h5_fabric(&p, Dim::Three, &si, bounds.clone(), Path::new("b")).unwrap();
    assert_eq!(back, fabric);
    let st = read_h5_stress(&p, &back, &si).unwrap();
    assert_eq!(st.stress, stresses.stress);
    assert_eq!(st.std, stresses.std.iter().zip(&stresses.stress).map(|(s, x)| if x.is_some() { *s } else { None }).collect::<Vec<_>>());

    // Declared units that disagree with the file's attributes.
    let e = read_h5_fabric(&p, Dim::Three, &units, bounds.clone(), Path::new("b")).unwrap_err();
    assert!(e.to_string().contains("column '@length_unit'") && e.to_string().contains("\"m\" but the manifest declares \"mm\""), "{e}");
    // A 2D reading of a 3D file names the unknown dataset.
    let e = read_h5_fabric(&p, Dim::Two, &si, vec![], Path::new("b")).unwrap_err();
    assert!(e.to_string().contains("fabric.h5: column 'grains/z': unknown dataset 'z'"), "{e}");

    // Malformed files: a NaN volume, columns of different lengths, a missing group.
    let bad = d.path().join("bad.h5");
    {
        let fl = hdf5_metno::File::create(&bad).unwrap();
        let g = fl.create_group("grains").unwrap();
        g.new_dataset::<i64>().shape(2).create("grain").unwrap().write_raw(&[1i64, 2]).unwrap();
        for c in ["x", "y", "z"] {
            g.new_dataset::<f64>().shape(2).create(c).unwrap().write_raw(&[0.0, 1.0]).unwrap();
        }
        g.new_dataset::<f64>().shape(2).create("volume").unwrap().write_raw(&[1.0, f64::NAN]).unwrap();
    }
    let e = read_h5_fabric(&bad, Dim::Three, &si, vec![], Path::new("b")).unwrap_err();
    assert!(e.to_string().contains("bad.h5: column 'grains/volume[1]'"), "{e}");
    {
        let fl = hdf5_metno::File::open_rw(&bad).unwrap();
        let g = fl.group("grains").unwrap();
        g.unlink("volume").unwrap();
        g.new_dataset::<f64>().shape(3).create("volume").unwrap().write_raw(&[1.0, 1.0, 1.0]).unwrap();
    }
    let e = read_h5_fabric(&bad, Dim::Three, &si, vec![], Path::new("b")).unwrap_err();
    assert!(e.to_string().contains("must have the same length"), "{e}");
    let empty = d.path().join("empty.h5");
    hdf5_metno::File::create(&empty).unwrap();
    let e = read_h5_fabric(&empty, Dim::Three, &si, vec![], Path::new("b")).unwrap_err();
    assert!(e.to_string().contains("no group '/grains'"), "{e}");

    // Through a manifest: fabric = "….h5" and stress = "….h5".
    let mtext = format!(
        "[campaign]\nname = \"h5\"\ndimensions = 3\nlength_unit = \"m\"\nstress_unit = \"Pa\"\nforce_unit = \"N\"\n\n[[boundary]]\nname = \"zmin\"\nnormal = [0, 0, -1]\nsmooth = true\n\n[[boundary]]\nname = \"zmax\"\nnormal = [0, 0, 1]\nsmooth = false\narea = 2.0\n\n[[increment]]\nid = 3\nfabric = \"fabric.h5\"\nstress = \"fabric.h5\"\nboundary_force = {{ zmax = [0, 0, -1] }}\n"
    );
    let mp = write(d.path(), "campaign.toml", &mtext);
    let m = Manifest::read(&mp).unwrap();
    let li = load_increment(&m, &m.increments[0]).unwrap();
    assert_eq!(li.fabric, fabric);
    assert_eq!(li.stresses.stress, stresses.stress);
    let _ = BTreeMap::<i32, i32>::new();
}

#[test]
fn the_documented_example_reads() {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/manifest.md")).unwrap();
    let start = doc.find("```toml\n").unwrap() + 8;
    let end = start + doc[start..].find("```").unwrap();
    let m = Manifest::from_toml(Path::new("docs/campaign.toml"), &doc[start..end]).unwrap();
    assert_eq!(m.increments.len(), 100);
    assert_eq!(m.solver.method, Method::Conic { friction: Some(0.5) });
    assert_eq!(m.matching.fit.min_inliers, 6);
    match &m.increments[7].stress {
        StressSpec::Strain { path, format, .. } => {
            assert_eq!(path, &PathBuf::from("docs/scan_007/grains.out"));
            assert_eq!(*format, StrainFormat::Hexrd);
        }
        s => panic!("{s:?}"),
    }
}

/// Prints the check report of the fixture (`cargo test --test manifest_campaign show_check -- --ignored --nocapture`).
#[test]
#[ignore]
fn show_check() {
    println!("{}", check(&ensure_fixture().join("campaign.toml")).unwrap().render());
}

/// A strain table keyed by CT label (no positions) is paired by id: only the ids that are not CT
/// grains are unmatched (they used to be counted again as "without a position"); and a `[material]`
/// with its own constants but no `stress_unit` reads them in the campaign's (issue 3:
/// `stress_unit = "MPa"  # of stresses, stiffnesses and applied_stress`).
#[test]
fn a_strain_table_without_positions_pairs_by_id_and_the_material_takes_the_campaign_unit() {
    let fixture = ensure_fixture();
    let dir = std::env::temp_dir().join(format!("gf-by-id-{}", std::process::id()));
    for f in ["grains.csv", "contacts.csv"] {
        write(&dir, &format!("fabric/{f}"), &std::fs::read_to_string(fixture.join("fabric").join(f)).unwrap());
    }
    // Grains 1..=18 but 5, and 999 (not a CT grain); a uniaxial strain with a shear.
    let eps = |i: usize| [1e-4 * i as f64, -2e-5, 3e-5, 0.0, 1e-5, -4e-5];
    let mut strain = String::from("grain,exx,eyy,ezz,eyz,exz,exy\n");
    for i in (1..=18).filter(|&i| i != 5).chain([999]) {
        let e = eps(i);
        strain += &format!("{i},{},{},{},{},{},{}\n", e[0], e[1], e[2], e[3], e[4], e[5]);
    }
    write(&dir, "strain.csv", &strain);
    let manifest = r#"[campaign]
name = "by-id"
dimensions = 3
length_unit = "mm"
stress_unit = "MPa"
force_unit = "N"

[material]
model = "isotropic"
youngs_modulus = 70000.0
poisson_ratio = 0.2

[[boundary]]
name = "zmin"
normal = [0.0, 0.0, -1.0]
smooth = true

[[boundary]]
name = "zmax"
normal = [0.0, 0.0, 1.0]
smooth = true

[matching]
tolerance = 0.2
frame_transform = { rotation_vector_deg = [0.0, 0.0, 0.0], translation = [0.0, 0.0, 0.0] }

[[increment]]
id = 0
grains = "fabric/grains.csv"
contacts = "fabric/contacts.csv"
strain = "strain.csv"
strain_format = "table"
"#;
    let mp = write(&dir, "campaign.toml", manifest);
    let m = Manifest::read(&mp).unwrap();
    let li = load_increment(&m, &m.increments[0]).unwrap();
    let mo = li.report.matching.as_ref().unwrap();
    assert!(mo.by_id);
    assert_eq!(mo.pairs, 17);
    assert_eq!(mo.unmatched_dif, vec![999]);
    assert!(mo.no_position.is_empty(), "{:?}", mo.no_position);
    assert_eq!(mo.unmatched_ct, vec![GrainId(5)]);
    // σ = λ tr(ε) I + 2G ε with E = 70 GPa (the campaign's MPa), ν = 0.2.
    let (e_pa, nu) = (70e9, 0.2);
    let (lam, g2) = (e_pa * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), e_pa / (1.0 + nu));
    for i in [1usize, 7, 18] {
        let e = eps(i);
        let em = Mat3::new(e[0], e[5], e[4], e[5], e[1], e[3], e[4], e[3], e[2]);
        let want = Mat3::identity() * (lam * em.trace()) + em * g2;
        let got = li.stresses.stress[i - 1].unwrap().0;
        assert!((got - want).amax() <= 1e-9 * want.amax(), "grain {i}: {got} against {want}");
    }
    let text = check(&mp).unwrap().render();
    assert!(text.contains("unmatched: 1 CT, 1 diffraction"), "{text}");
    // Paired by id, the table needs no [matching]: no tolerance, and its tensors are in the CT
    // frame (the identity transform). The same stresses.
    let bare = manifest.replace("[matching]\ntolerance = 0.2\nframe_transform = { rotation_vector_deg = [0.0, 0.0, 0.0], translation = [0.0, 0.0, 0.0] }\n", "");
    assert!(!bare.contains("[matching]"));
    let bp = write(&dir, "bare.toml", &bare);
    let mb = Manifest::read(&bp).unwrap();
    let lb = load_increment(&mb, &mb.increments[0]).unwrap();
    assert!(lb.report.matching.as_ref().unwrap().by_id);
    assert_eq!(lb.stresses.stress, li.stresses.stress);
    // With positions, a table is matched by position: then the tolerance is needed, and its
    // absence is the increment's error at the manifest's `strain` line.
    let mut located = String::from("grain,x,y,z,exx,eyy,ezz,eyz,exz,exy\n");
    for i in 1..=3 {
        located += &format!("{i},0,0,{i},1e-4,0,0,0,0,0\n");
    }
    write(&dir, "strain.csv", &located);
    let e = load_increment(&mb, &mb.increments[0]).unwrap_err().to_string();
    assert!(e.contains("bare.toml:") && e.contains("increment 0") && e.contains("set [matching] tolerance"), "{e}");
    // A material.toml on its own still needs its unit.
    let own = Material::from_toml(&dir.join("m.toml"), "model = \"isotropic\"\nyoungs_modulus = 70000.0\npoisson_ratio = 0.2\n").unwrap_err();
    assert_eq!(own.column.as_deref(), Some("stress_unit"), "{own}");
    std::fs::remove_dir_all(&dir).ok();
}

// ------------------------------------------------------------------ labelled volumes: platens

/// A 24³ 16-bit TIFF: label 1 a top platen (the slices k ≥ 21), grain 2 a ball (centre
/// (12, 12, 15), radius 6) pressed into it, grain 3 a ball (centre (12, 12, 4), radius 5.5) under
/// grain 2 and through the zmin face, and grain 4 a small box on the xmin face (cut by the field
/// of view, touching nothing). Two balls share voxels by power distance (the radical plane).
fn platen_volume(dir: &Path) -> PathBuf {
    let n = 24;
    let balls = [(2u16, [12.0, 12.0, 15.0], 6.0), (3u16, [12.0, 12.0, 4.0], 5.5)];
    let mut v = vec![0u16; n * n * n];
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let p = [i as f64, j as f64, k as f64];
                let best = balls
                    .iter()
                    .map(|(l, c, r)| (*l, (0..3).map(|d| (p[d] - c[d]).powi(2)).sum::<f64>() - r * r))
                    .filter(|(_, pw)| *pw <= 0.0)
                    .min_by(|a, b| a.1.total_cmp(&b.1));
                let idx = (k * n + j) * n + i;
                if k >= 21 {
                    v[idx] = 1;
                } else if let Some((l, _)) = best {
                    v[idx] = l;
                } else if i < 3 && (2..5).contains(&j) && (10..13).contains(&k) {
                    v[idx] = 4;
                }
            }
        }
    }
    let path = dir.join("platen.tif");
    let f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut e = tiff::encoder::TiffEncoder::new(f).unwrap();
    for k in 0..n {
        e.write_image::<tiff::encoder::colortype::Gray16>(n as u32, n as u32, &v[k * n * n..(k + 1) * n * n]).unwrap();
    }
    path
}

const PLATEN_MANIFEST: &str = r#"[campaign]
name = "platen"
dimensions = 3
length_unit = "um"
stress_unit = "MPa"
force_unit = "N"

[[boundary]]
name = "top"
normal = [0.0, 0.0, 1.0]
smooth = false

[[boundary]]
name = "bottom"
normal = [0.0, 0.0, -1.0]
smooth = false

[[increment]]
id = 0
labels = "platen.tif"
voxel_size = 10.0
platens = { 1 = "top" }
"#;

#[test]
fn manifest_platen_label_is_a_boundary_not_a_grain() {
    use grainforce::fabric::volume::{extract_fabric, Face, VolumeParams};
    use grainforce::fabric::Partner;
    let d = tempfile::tempdir().unwrap();
    let vol = platen_volume(d.path());
    let mp = write(d.path(), "campaign.toml", PLATEN_MANIFEST);
    let m = Manifest::read(&mp).unwrap();
    let h = match &m.increments[0].fabric {
        FabricSpec::Volume { platens, min_area, exclude_cut, voxel_size, .. } => {
            assert_eq!(platens, &vec![(1, "top".to_string())]);
            assert_eq!((*min_area, *exclude_cut), (None, false));
            assert!(close(*voxel_size, 1e-5), "10 um");
            *voxel_size
        }
        f => panic!("{f:?}"),
    };
    let f = load_increment(&m, &m.increments[0]).unwrap().fabric;
    let ids: Vec<i64> = f.grains.iter().map(|g| g.id.0).collect();
    assert_eq!(ids, vec![2, 3, 4], "label 1 is the platen, not a grain");
    let partner = |c: &grainforce::fabric::Contact| match c.b {
        Partner::Grain(b) => f.grains[b].id.0.to_string(),
        Partner::Boundary(b) => f.boundaries[b].name.clone(),
    };
    let pairs: Vec<(i64, String)> = f.contacts.iter().map(|c| (f.grains[c.a].id.0, partner(c))).collect();
    assert_eq!(pairs, vec![(2, "3".into()), (2, "top".into()), (3, "bottom".into())]);
    let top = &f.contacts[1];
    assert_eq!(top.normal, Some(Vec3::z()), "the declared boundary's outward normal");
    // The shared faces lie between the slices k = 20 and 21.
    assert!((top.point.z - 20.5e-5).abs() < 1e-15, "{}", top.point.z);
    assert!((top.point.x - 12e-5).abs() < 1e-15 && (top.point.y - 12e-5).abs() < 1e-15, "{:?}", top.point);
    // Exactly what `grainforce fabric --platen 1=top --boundary zmin=bottom` extracts.
    let mut p = VolumeParams::new(h);
    p.platen_labels = vec![(1, "top".into())];
    p.domain_boundaries = vec![(Face::ZMin, "bottom".into())];
    let lib = extract_fabric(&vol, &p, &|_, _| {}).unwrap();
    assert_eq!(lib.contacts.len(), 3);
    // The command refuses a platen label absent from the volume (a typo), as `platens` does,
    // before writing anything.
    let out = vol.with_file_name("typo");
    let o = output_serial(std::process::Command::new(env!("CARGO_BIN_EXE_grainforce")).arg("fabric").arg(&vol).args(["--voxel-size", "10um", "--platen", "99=top", "-q", "-o"]).arg(&out));
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("--platen 99=top") && e.contains("no voxel has that label"), "{e}");
    assert!(!out.exists());
    // An output that is a file is refused before the extraction.
    std::fs::write(&out, "not a directory").unwrap();
    let o = output_serial(std::process::Command::new(env!("CARGO_BIN_EXE_grainforce")).arg("fabric").arg(&vol).args(["--voxel-size", "10um", "-q", "-o"]).arg(&out));
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("is a file") && e.contains("typo"), "{e}");
    for (a, b) in f.contacts.iter().zip(&lib.contacts) {
        assert_eq!((a.point, a.area), (b.point, Some(b.area)));
    }

    // Without `platens` the platen is a grain (label 1) and the top face a boundary contact of it:
    // what a manifest could only do before.
    let without = PLATEN_MANIFEST.replace("platens = { 1 = \"top\" }\n", "");
    let m0 = Manifest::from_toml(&mp, &without).unwrap();
    let f0 = load_increment(&m0, &m0.increments[0]).unwrap().fabric;
    assert!(f0.grains.iter().any(|g| g.id.0 == 1));

    // exclude_cut drops grain 4 (on the xmin face, not a boundary); min_area (um²) drops the
    // contacts of fewer shared faces × h² than that.
    let smallest = lib.contacts.iter().map(|c| c.faces).min().unwrap();
    let want: Vec<(u32, String)> = lib
        .contacts
        .iter()
        .filter(|c| c.faces > smallest)
        .map(|c| (c.grain_a, match &c.partner {
            grainforce::fabric::volume::VolumePartner::Grain(b) => b.to_string(),
            grainforce::fabric::volume::VolumePartner::Boundary(n) => n.clone(),
        }))
        .collect();
    assert_eq!(want.len(), 2, "one contact is the smallest: {:?}", lib.contacts.iter().map(|c| c.faces).collect::<Vec<_>>());
    // In um², length_unit squared: (smallest + 1) faces of (10 um)².
    let cut = PLATEN_MANIFEST.replace("platens =", &format!("exclude_cut = true\nmin_area = {}\nplatens =", (smallest + 1) as f64 * 100.0));
    let m1 = Manifest::from_toml(&mp, &cut).unwrap();
    let f1 = load_increment(&m1, &m1.increments[0]).unwrap().fabric;
    assert_eq!(f1.grains.iter().map(|g| g.id.0).collect::<Vec<_>>(), vec![2, 3]);
    let kept: Vec<(u32, String)> = f1
        .contacts
        .iter()
        .map(|c| (f1.grains[c.a].id.0 as u32, match c.b {
            Partner::Grain(b) => f1.grains[b].id.0.to_string(),
            Partner::Boundary(b) => f1.boundaries[b].name.clone(),
        }))
        .collect();
    assert_eq!(kept, want);
    // A threshold of exactly a contact's faces × h² keeps it: 4 h² is 4 faces, not 5.
    assert_eq!(grainforce::campaign::load::min_area_faces(smallest as f64 * 1e-10, 1e-5), smallest);
    assert_eq!(grainforce::campaign::load::min_area_faces(4.0 * 6.5e-6 * 6.5e-6, 6.5e-6), 4);
    assert_eq!(grainforce::campaign::load::min_area_faces(4.01 * 6.5e-6 * 6.5e-6, 6.5e-6), 5);
}

/// The grains cut by the field of view reach the results file as `grain_cut`: from the labelled
/// volume, and from the `cut` column of the fabric tables (CSV and HDF5) that `grainforce fabric`
/// writes; a fabric without one says nothing (NaN).
#[test]
fn cut_grains_are_marked_in_the_results_file() {
    let d = tempfile::tempdir().unwrap();
    let vol = platen_volume(d.path());
    let bin = env!("CARGO_BIN_EXE_grainforce");
    // Grain 4 touches the undeclared xmin face: cut; 2 and 3 touch only the platen and the
    // declared zmin face (bottom).
    let mp = write(d.path(), "campaign.toml", PLATEN_MANIFEST);
    let m = Manifest::read(&mp).unwrap();
    assert_eq!(load_increment(&m, &m.increments[0]).unwrap().report.cut_grains, Some(vec![4]));
    for fmt in ["csv", "h5"] {
        let o = output_serial(std::process::Command::new(bin).arg("fabric")
            .arg(&vol)
            .args(["--voxel-size", "10um", "--platen", "1=top", "--boundary", "zmin=bottom", "--format", fmt, "-q", "-o"])
            .arg(d.path().join(fmt)));
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let from_tables = PLATEN_MANIFEST.replace("labels = \"platen.tif\"\nvoxel_size = 10.0\nplatens = { 1 = \"top\" }\n", "grains = \"csv/grains.csv\"\ncontacts = \"csv/contacts.csv\"\n");
    let from_h5 = PLATEN_MANIFEST.replace("labels = \"platen.tif\"\nvoxel_size = 10.0\nplatens = { 1 = \"top\" }\n", "fabric = \"h5/fabric.h5\"\n");
    assert_ne!(from_tables, PLATEN_MANIFEST);
    // `grainforce fabric` writes SI.
    let (from_tables, from_h5) = (from_tables.replace("length_unit = \"um\"", "length_unit = \"m\""), from_h5.replace("length_unit = \"um\"", "length_unit = \"m\""));
    for text in [&from_tables, &from_h5] {
        let m = Manifest::from_toml(&mp, text).unwrap();
        assert_eq!(load_increment(&m, &m.increments[0]).unwrap().report.cut_grains, Some(vec![4]), "{text}");
    }
    // Without the column: not known.
    let g = std::fs::read_to_string(d.path().join("csv/grains.csv")).unwrap();
    let stripped: String = g
        .lines()
        .map(|l| if l.starts_with('#') { l.to_string() } else { l.split(',').take(5).collect::<Vec<_>>().join(",") })
        .map(|l| l + "\n")
        .collect();
    std::fs::write(d.path().join("csv/grains.csv"), stripped).unwrap();
    let m = Manifest::from_toml(&mp, &from_tables).unwrap();
    assert_eq!(load_increment(&m, &m.increments[0]).unwrap().report.cut_grains, None);

    // Through a run: stresses for grains 2 and 3 (uniaxial along z, compressive), the results
    // file marks grain 4 only.
    write(d.path(), "stress.csv", "grain,sxx,syy,szz,syz,sxz,sxy\n2,0,0,-1,0,0,0\n3,0,0,-1,0,0,0\n4,0,0,0,0,0,0\n");
    let with_stress = PLATEN_MANIFEST.replace("voxel_size = 10.0\n", "voxel_size = 10.0\nstress = \"stress.csv\"\n");
    write(d.path(), "campaign.toml", &with_stress);
    let o = output_serial(std::process::Command::new(bin).current_dir(d.path()).args(["run", "campaign.toml", "-o", "r.nc", "-q"]));
    let r = grainforce::output::netcdf::read_results(&d.path().join("r.nc")).unwrap_or_else(|e| panic!("{e}; {}", String::from_utf8_lossy(&o.stderr)));
    let inc = &r.increments[0];
    let cut: BTreeMap<i64, f64> = inc.grains.iter().map(|g| (g.id, g.extra.get("grain_cut").copied().unwrap_or(f64::NAN))).collect();
    assert_eq!(cut, BTreeMap::from([(2, 0.0), (3, 0.0), (4, 1.0)]), "status {} {}", inc.status, inc.message);
}

#[test]
fn manifest_platen_errors_name_the_line_and_key() {
    let d = tempfile::tempdir().unwrap();
    platen_volume(d.path());
    let mp = d.path().join("campaign.toml");
    let read_err = |text: &str| Manifest::from_toml(&mp, text).unwrap_err();
    // Line 22 is `platens = …`.
    assert_eq!(PLATEN_MANIFEST.lines().nth(21), Some("platens = { 1 = \"top\" }"));
    for (to, needle) in [
        ("platens = { 1 = \"lid\" }", "'lid' is not a declared [[boundary]] (declared: top, bottom)"),
        ("platens = { top = \"top\" }", "'top' is not a label"),
        ("platens = { 0 = \"top\" }", "'0' is not a label"),
        ("platens = { 1 = 3 }", "give the name of a declared [[boundary]]"),
        ("platens = { 1 = \"top\", 01 = \"bottom\" }", "label 1 is given twice"),
        ("platens = { 1 = \"top\" }\nmin_area = -1.0", "min_area = -1 must be ≥ 0"),
    ] {
        let e = read_err(&PLATEN_MANIFEST.replace("platens = { 1 = \"top\" }", to));
        assert!(e.to_string().contains(needle), "{to}: {e}");
        let key = if to.contains("min_area") { "min_area" } else { "platens" };
        assert_eq!(e.column.as_deref(), Some(&*format!("increment.{key}")), "{e}");
        assert_eq!(e.line, Some(if key == "platens" { 22 } else { 23 }), "{e}");
    }
    // For a fabric that is not a labelled volume.
    let tables = PLATEN_MANIFEST.replace("labels = \"platen.tif\"\nvoxel_size = 10.0\n", "grains = \"g.csv\"\ncontacts = \"c.csv\"\n");
    let e = read_err(&tables);
    assert!(e.to_string().contains("platens is for a labelled volume"), "{e}");
    // A label that is not in the volume: an error at the platens line naming the volume.
    let m = Manifest::from_toml(&mp, &PLATEN_MANIFEST.replace("1 = \"top\"", "1 = \"top\", 9 = \"bottom\"")).unwrap();
    let e = load_increment(&m, &m.increments[0]).unwrap_err();
    assert_eq!(e.line, Some(22), "{e}");
    assert!(e.to_string().contains("platen label 9 ('bottom') is not in the labelled volume") && e.to_string().contains("platen.tif"), "{e}");
}
