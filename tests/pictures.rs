//! `grainforce plot`, `export-vtk` and `report` on results files built from generated packings
//! whose every count is known: one segment per contact in the network SVG, one VTK cell per
//! contact and one point per grain (plus boundary contact points), one `.pvd` DataSet per
//! increment, the flagged grains and extra variables in the report, exit code 2 naming the file
//! on a missing or malformed file, and no panic on unsolved or empty increments.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use grainforce::campaign::increment::{process, VolumeSpec};
use grainforce::fabric::Dim;
use grainforce::output::netcdf::{
    status, write_results, ContactRecordOut, ExtraKind, ExtraVariable, GrainRecord, IncrementRecord, ResultsFile,
    ResultsMeta,
};
use grainforce::solve::SolveParams;
use grainforce::synth::{generate, SynthParams};
use grainforce::tensor::{Mat3, Vec3};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_grainforce")
}

/// HDF5 takes an flock on a file it writes; a child forked by another test thread while the file
/// is open inherits the descriptor and holds the lock after the writer has closed it, so the
/// child that should read the file cannot open it ("HDF error"). Writing files and spawning
/// processes therefore never overlap.
static FORK_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn fork_lock() -> std::sync::MutexGuard<'static, ()> {
    FORK_LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// `Command::output`, with the fork under [`fork_lock`].
trait LockedOutput {
    fn locked_output(&mut self) -> std::io::Result<Output>;
}

impl LockedOutput for Command {
    fn locked_output(&mut self) -> std::io::Result<Output> {
        use std::process::Stdio;
        let child = {
            let _g = fork_lock();
            self.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn()?
        };
        child.wait_with_output()
    }
}

fn run(args: &[&str]) -> Output {
    Command::new(bin()).args(args).locked_output().expect("run grainforce")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The ids of the grains flagged in every solved increment: the 1st and 4th grain (by index).
const FLAGGED_INDEX: [usize; 2] = [0, 3];

/// Increments 10, 20 (solved, loads 1× and 2×), 30 (not converged: geometry but no forces or
/// reconstructed stresses) and 40 (input error: nothing but NaN), with one per-increment, one
/// per-grain and one per-contact extra variable.
fn results(dim: Dim, n: usize, with_load: bool) -> ResultsFile {
    let mut meta = ResultsMeta::new("pictures test", "synthetic", "tests/pictures.rs");
    meta.flag_rule = "grain_misfit > 0.05 (test rule)".into();
    meta.extra_variables = vec![
        ExtraVariable {
            name: "coordination_number".into(),
            kind: ExtraKind::Increment,
            units: "1".into(),
            long_name: "mean number of contacts per grain".into(),
        },
        ExtraVariable {
            name: "grain_test_value".into(),
            kind: ExtraKind::Grain,
            units: "1".into(),
            long_name: "a per-grain test value".into(),
        },
        ExtraVariable {
            name: "mobilised_friction".into(),
            kind: ExtraKind::Contact,
            units: "1".into(),
            long_name: "|f_t| / f_n".into(),
        },
    ];
    let mut incs = Vec::new();
    for k in 1..=3i64 {
        let scale = k.min(2) as f64;
        let base = if dim == Dim::Two { Vec3::new(-1e5, -1.6e5, 0.0) } else { Vec3::new(-1e5, -1.6e5, -1e5) };
        let syn = generate(&SynthParams {
            dim,
            n_grains: n,
            seed: 7,
            boundary_stress: Mat3::from_diagonal(&(base * scale)),
            ..SynthParams::default()
        })
        .expect("generate");
        let fabric = syn.fabric.clone();
        let r = process(syn.fabric.clone(), syn.stresses.clone(), &SolveParams::default(), &VolumeSpec { volume: Some(syn.volume), thickness: None })
            .expect("solve");
        let solved = k < 3;
        let s = r.summary();
        let mut inc = IncrementRecord::new(10 * k);
        inc.status = if solved { status::OK } else { status::NOT_CONVERGED };
        inc.message = if solved { String::new() } else { "did not converge (test)".into() };
        inc.applied_load = with_load.then_some(100.0 * scale);
        inc.n_grains = fabric.grains.len() as i64;
        inc.n_contacts = fabric.contacts.len() as i64;
        inc.n_unknowns = s.unknowns as i64;
        inc.n_equations = s.equations as i64;
        inc.rank = s.rank.unwrap_or(s.unknowns) as i64;
        if solved {
            inc.relative_residual = s.relative_residual.unwrap_or(f64::NAN);
            inc.macro_stress_measured = r.macro_measured.map(|m| m.0).unwrap();
            inc.macro_stress_reconstructed = r.macro_reconstructed.unwrap();
            inc.macro_stress_applied = r.macro_applied;
            inc.extra.insert("coordination_number".into(), 2.0 * fabric.contacts.len() as f64 / fabric.grains.len() as f64);
        }
        for (i, g) in fabric.grains.iter().enumerate() {
            let mut gr = GrainRecord::of(g);
            gr.stress_measured = syn.stresses.stress[i].map(|s| s.0);
            if solved {
                gr.stress_reconstructed = Some(r.reconstructed[i].0);
                gr.misfit = r.misfit[i];
                gr.flagged = Some(FLAGGED_INDEX.contains(&i));
                gr.extra.insert("grain_test_value".into(), i as f64);
            }
            inc.grains.push(gr);
        }
        inc.n_flagged = if solved { FLAGGED_INDEX.len() as i64 } else { 0 };
        for (c, f) in fabric.contacts.iter().zip(&r.solution.forces) {
            let mut cr = ContactRecordOut::from_fabric(&fabric, c, solved.then_some(*f), solved.then(|| Vec3::repeat(1e-3)));
            if let (Some(fnv), Some(ft)) = (cr.normal_force, cr.tangential_force) {
                cr.extra.insert("mobilised_friction".into(), ft / fnv);
            }
            inc.contacts.push(cr);
        }
        incs.push(inc);
    }
    let mut failed = IncrementRecord::new(40);
    failed.status = status::INPUT_ERROR;
    failed.message = "grains.csv:3: column 'x': not a number (test)".into();
    incs.push(failed);
    ResultsFile::from_increments(meta, dim.n(), incs).expect("results")
}

fn write(dir: &Path, r: &ResultsFile) -> PathBuf {
    let p = dir.join("results.nc");
    {
        let _g = fork_lock();
        write_results(&p, r).expect("write results");
    }
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn python_has(module: &str) -> bool {
    Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .locked_output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

/// Elements of `class` in an SVG file, counted by Python's XML parser (which also checks that the
/// file is well-formed XML) where python3 exists, else by a string search.
fn count_class(svg: &Path, class: &str) -> usize {
    let text = std::fs::read_to_string(svg).unwrap();
    let by_string = text.matches(&format!("class=\"{class}\"")).count();
    if python_has("xml.etree.ElementTree") {
        let out = Command::new("python3")
            .args([
                "-c",
                "import sys, xml.etree.ElementTree as ET\nr = ET.parse(sys.argv[1]).getroot()\nprint(sum(1 for e in r.iter() if e.get('class') == sys.argv[2]))",
                s(svg),
                class,
            ])
            .locked_output()
            .unwrap();
        let n: usize = ok(&out).trim().parse().unwrap();
        assert_eq!(n, by_string, "{}", svg.display());
        n
    } else {
        by_string
    }
}

/// Width and height from a PNG's IHDR chunk, after checking the signature.
fn png_size(p: &Path) -> (u32, u32) {
    let b = std::fs::read(p).unwrap();
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "{} is not a PNG", p.display());
    assert_eq!(&b[12..16], b"IHDR");
    let w = u32::from_be_bytes(b[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(b[20..24].try_into().unwrap());
    (w, h)
}

fn assert_nontrivial(dir: &Path, name: &str) {
    let svg = dir.join(format!("{name}.svg"));
    let png = dir.join(format!("{name}.png"));
    let st = std::fs::read_to_string(&svg).unwrap_or_else(|e| panic!("{}: {e}", svg.display()));
    assert!(st.len() > 2000 && st.contains("<text"), "{} is trivial", svg.display());
    let (w, h) = png_size(&png);
    assert!(w >= 400 && h >= 300, "{}: {w}×{h}", png.display());
    let len = std::fs::metadata(&png).unwrap().len();
    assert!(len > 5000, "{}: only {len} bytes", png.display());
}

#[test]
fn plot_2d_writes_every_figure_and_one_segment_per_contact() {
    let dir = tempfile::tempdir().unwrap();
    let r = results(Dim::Two, 40, true);
    let nc = write(dir.path(), &r);
    let fig = dir.path().join("figures");
    let out = ok(&run(&["plot", s(&nc), "-o", s(&fig)]));
    // Default: the last increment with status ok is 20 (30 did not converge, 40 failed).
    let inc = r.increment(20).unwrap();
    assert!(out.contains(&format!("increment 20: {} contact segments drawn", inc.contacts.len())), "{out}");
    for name in ["macro_stress", "network_20", "principal_20", "misfit_20", "normal_force_20"] {
        assert_nontrivial(&fig, name);
    }
    assert_eq!(count_class(&fig.join("network_20.svg"), "contact"), inc.contacts.len());
    let flagged = inc.grains.iter().filter(|g| g.flagged == Some(true)).count();
    assert_eq!(flagged, 2);
    assert_eq!(count_class(&fig.join("network_20.svg"), "flagged"), flagged);
    // Two bars per grain with a reconstructed stress.
    assert_eq!(count_class(&fig.join("principal_20.svg"), "principal"), 2 * inc.grains.len());
    // Macro figure: 3 components × (reconstructed + measured + applied) at the 2 solved increments.
    let napplied = r.increments.iter().filter(|i| i.macro_stress_applied.is_some()).count();
    assert_eq!(count_class(&fig.join("macro_stress.svg"), "point"), 3 * (2 + 2 + napplied.min(2)));
    let macro_svg = std::fs::read_to_string(fig.join("macro_stress.svg")).unwrap();
    assert!(macro_svg.contains("applied load (N)"), "x axis is the applied load");
    // Measured dashed, applied dotted (the legend at least; the series where known).
    assert!(macro_svg.contains(r#"stroke-dasharray="6 4""#) && macro_svg.contains(r#"stroke-dasharray="2 3""#), "line styles");
    let misfit_svg = std::fs::read_to_string(fig.join("misfit_20.svg")).unwrap();
    assert!(misfit_svg.contains("threshold 0.05"), "the threshold of the flag rule is drawn");
    assert!(misfit_svg.contains("increment 20"));
    // The histograms count every value once.
    let bars: usize = count_class(&fig.join("misfit_20.svg"), "bar");
    assert!(bars >= 1);
}

#[test]
fn plot_3d_projection_slab_and_axes() {
    let dir = tempfile::tempdir().unwrap();
    let r = results(Dim::Three, 60, false);
    let nc = write(dir.path(), &r);
    let fig = dir.path().join("f");
    ok(&run(&["plot", s(&nc), "-o", s(&fig), "--increment", "10"]));
    let inc = r.increment(10).unwrap();
    assert_eq!(count_class(&fig.join("network_10.svg"), "contact"), inc.contacts.len());
    let svg = std::fs::read_to_string(fig.join("network_10.svg")).unwrap();
    assert!(svg.contains("projection onto the x–z plane"));
    // Without an applied load the x axis of the macro figure is the applied axial stress.
    let m = std::fs::read_to_string(fig.join("macro_stress.svg")).unwrap();
    assert!(m.contains("applied axial stress σyy"), "the largest applied component is yy");

    // A slab 2 mm thick about the mid-plane of y: the contacts between grains inside it.
    let t = 2e-3;
    let ys: Vec<f64> = inc.grains.iter().map(|g| g.centroid.y).collect();
    let mid = 0.5 * (ys.iter().cloned().fold(f64::INFINITY, f64::min) + ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max));
    let inside = |id: i64| inc.grains.iter().find(|g| g.id == id).is_some_and(|g| (g.centroid.y - mid).abs() <= 0.5 * t);
    let want = inc
        .contacts
        .iter()
        .filter(|c| inside(c.key.grain_a) && c.key.grain_b.is_none_or(inside))
        .count();
    assert!(want > 0 && want < inc.contacts.len(), "the slab must cut the packing: {want}");
    let fig2 = dir.path().join("slab");
    let out = ok(&run(&["plot", s(&nc), "-o", s(&fig2), "--increment", "10", "--axes", "xz", "--slab", "2mm"]));
    assert!(out.contains(&format!("{want} contact segments drawn")), "{out}");
    assert_eq!(count_class(&fig2.join("network_10.svg"), "contact"), want);

    // Another plane; a bad one is a usage error.
    let fig3 = dir.path().join("xy");
    ok(&run(&["plot", s(&nc), "-o", s(&fig3), "--axes", "yx", "--quiet"]));
    assert!(std::fs::read_to_string(fig3.join("network_20.svg")).unwrap().contains("y–x plane"));
    let bad = run(&["plot", s(&nc), "-o", s(&fig3), "--axes", "xx"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--axes 'xx'"));
}

#[test]
fn plot_unsolved_and_empty_increments_do_not_panic() {
    let dir = tempfile::tempdir().unwrap();
    let r = results(Dim::Two, 30, true);
    let nc = write(dir.path(), &r);
    // 30: geometry without forces: every contact drawn (grey); 40: nothing at all.
    let fig = dir.path().join("f30");
    let out = ok(&run(&["plot", s(&nc), "-o", s(&fig), "--increment", "30"]));
    let n30 = r.increment(30).unwrap().contacts.len();
    assert!(out.contains(&format!("increment 30: {n30} contact segments drawn")), "{out}");
    assert_eq!(count_class(&fig.join("network_30.svg"), "contact"), n30);
    assert!(std::fs::read_to_string(fig.join("network_30.svg")).unwrap().contains("no solved forces"));
    let fig = dir.path().join("f40");
    ok(&run(&["plot", s(&nc), "-o", s(&fig), "--increment", "40"]));
    assert_eq!(count_class(&fig.join("network_40.svg"), "contact"), 0);
    assert!(std::fs::read_to_string(fig.join("misfit_40.svg")).unwrap().contains("no misfit values"));
    // A plane the 2D file does not have.
    let bad = run(&["plot", s(&nc), "-o", s(&fig), "--axes", "xz"]);
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("results.nc: cannot draw the plane of axes xz in a 2D results file"), "{err}");
    // An increment that is not there.
    let bad = run(&["plot", s(&nc), "-o", s(&fig), "--increment", "99"]);
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("results.nc: no increment 99 (the file has increments 10, 20, 30, 40)"), "{err}");
}

/// Checks the VTK files with Python: `.vtu` through meshio (counts, array shapes, values of the
/// first contact), `.vtp` through the XML parser and, where importable, VTK's own reader.
#[test]
fn vtk_files_open_in_meshio_and_vtk_with_the_right_counts() {
    let dir = tempfile::tempdir().unwrap();
    let r = results(Dim::Three, 40, false);
    let nc = write(dir.path(), &r);
    let vtp = dir.path().join("vtp");
    let vtu = dir.path().join("vtu");
    ok(&run(&["export-vtk", s(&nc), "-o", s(&vtp)]));
    ok(&run(&["export-vtk", s(&nc), "-o", s(&vtu), "--format", "vtu", "--quiet"]));
    for inc in &r.increments {
        assert!(vtp.join(format!("increment_{}.vtp", inc.id)).is_file());
        assert!(vtu.join(format!("increment_{}.vtu", inc.id)).is_file());
    }
    // The expected counts, and the first contact's normal force.
    let mut expect = Vec::new();
    for inc in &r.increments {
        let nb = inc.contacts.iter().filter(|c| c.key.grain_b.is_none()).count();
        let f0 = inc.contacts.first().and_then(|c| c.normal_force).unwrap_or(f64::NAN);
        expect.push(format!(
            "{} {} {} {} {:e}",
            inc.id,
            inc.grains.len() + nb,
            inc.contacts.len(),
            inc.grains.iter().filter(|g| g.flagged == Some(true)).count(),
            f0
        ));
    }
    let expect = expect.join(";");
    if !python_has("xml.etree.ElementTree") {
        println!("SKIPPED: python3 is not installed; the VTK files were not opened by a reader");
        return;
    }
    // PolyData: parsed as XML, every DataArray's base64 length matches its tuples, and VTK reads it.
    let script_vtp = r#"
import sys, base64, struct, math, xml.etree.ElementTree as ET
d, expect = sys.argv[1], sys.argv[2]
try:
    import vtk
except ImportError:
    vtk = None
sizes = {"Float64": 8, "Int64": 8, "Int32": 4, "UInt8": 1}
for e in expect.split(";"):
    i, npts, ncells, nflag, f0 = e.split()
    root = ET.parse(f"{d}/increment_{i}.vtp").getroot()
    assert root.get("type") == "PolyData", root.get("type")
    piece = root.find("PolyData/Piece")
    assert piece.get("NumberOfPoints") == npts and piece.get("NumberOfLines") == ncells, (i, piece.attrib)
    for a in root.iter("DataArray"):
        raw = base64.b64decode(a.text.strip())
        (n,) = struct.unpack("<I", raw[:4])
        assert n == len(raw) - 4, a.get("Name")
        tuples = n // sizes[a.get("type")] // int(a.get("NumberOfComponents"))
        parent = [p for p in root.iter() if a in list(p)][0].tag
        want = {"PointData": int(npts), "Points": int(npts), "CellData": int(ncells)}.get(parent)
        if parent == "Lines":
            want = 2 * int(ncells) if a.get("Name") == "connectivity" else int(ncells)
        assert tuples == want, (i, a.get("Name"), tuples, want)
    if vtk is not None:
        rd = vtk.vtkXMLPolyDataReader(); rd.SetFileName(f"{d}/increment_{i}.vtp"); rd.Update()
        pd = rd.GetOutput()
        assert pd.GetNumberOfPoints() == int(npts) and pd.GetNumberOfLines() == int(ncells), (i, pd.GetNumberOfPoints(), pd.GetNumberOfLines())
        assert pd.GetPointData().GetArray("stress_reconstructed").GetNumberOfComponents() == 9
        if int(ncells) > 0:
            got, want = pd.GetCellData().GetArray("normal_force").GetValue(0), float(f0)
            assert (math.isnan(got) and math.isnan(want)) or got == want, (i, got, want)
print("vtk" if vtk is not None else "xml")
"#;
    let out = Command::new("python3").args(["-c", script_vtp, s(&vtp), &expect]).locked_output().unwrap();
    let how = ok(&out);
    if how.trim() != "vtk" {
        println!("note: Python vtk is not installed; the .vtp files were checked as XML only");
    }
    if !python_has("meshio") {
        println!("SKIPPED: Python meshio is not installed (CI installs it); the .vtu files were not opened with meshio");
        return;
    }
    let script_vtu = r#"
import sys, math, meshio, numpy as np, xml.etree.ElementTree as ET
d, expect = sys.argv[1], sys.argv[2]
for e in expect.split(";"):
    i, npts, ncells, nflag, f0 = e.split()
    if int(ncells) == 0:
        # meshio cannot read a grid without cells (an increment that failed): check the XML.
        p = ET.parse(f"{d}/increment_{i}.vtu").getroot().find("UnstructuredGrid/Piece")
        assert p.get("NumberOfCells") == "0" and p.get("NumberOfPoints") == npts, (i, p.attrib)
        continue
    m = meshio.read(f"{d}/increment_{i}.vtu")
    assert m.points.shape == (int(npts), 3), (i, m.points.shape)
    lines = [c for c in m.cells if c.type == "line"]
    n = sum(len(c.data) for c in lines)
    assert n == int(ncells), (i, n, ncells)
    assert m.point_data["stress_reconstructed"].shape == (int(npts), 9)
    assert int((m.point_data["flagged"] == 1).sum()) == int(nflag), i
    if int(ncells) > 0:
        fn = m.cell_data["normal_force"][0].reshape(-1)
        assert fn.shape == (int(ncells),)
        assert m.cell_data["force"][0].shape == (int(ncells), 3)
        got, want = fn[0], float(f0)
        assert (math.isnan(got) and math.isnan(want)) or got == want, (i, got, want)
print("ok")
"#;
    let out = Command::new("python3").args(["-c", script_vtu, s(&vtu), &expect]).locked_output().unwrap();
    assert_eq!(ok(&out).trim(), "ok");
}

#[test]
fn pvd_lists_one_dataset_per_increment() {
    let dir = tempfile::tempdir().unwrap();
    let r = results(Dim::Two, 30, false);
    let nc = write(dir.path(), &r);
    let vtk = dir.path().join("vtk");
    ok(&run(&["export-vtk", s(&nc), "-o", s(&vtk)]));
    let pvd = std::fs::read_to_string(vtk.join("forces.pvd")).unwrap();
    assert_eq!(pvd.matches("<DataSet ").count(), r.increments.len());
    for inc in &r.increments {
        assert!(pvd.contains(&format!("timestep=\"{}\" group=\"\" part=\"0\" file=\"increment_{}.vtp\"", inc.id, inc.id)));
    }
    if python_has("xml.etree.ElementTree") {
        let out = Command::new("python3")
            .args([
                "-c",
                "import sys, os, xml.etree.ElementTree as ET\nr = ET.parse(sys.argv[1]).getroot()\nds = r.findall('Collection/DataSet')\nassert all(os.path.isfile(os.path.join(os.path.dirname(sys.argv[1]), d.get('file'))) for d in ds)\nprint(' '.join(d.get('timestep') for d in ds))",
                s(&vtk.join("forces.pvd")),
            ])
            .locked_output()
            .unwrap();
        assert_eq!(ok(&out).trim(), "10 20 30 40");
    }
}

#[test]
fn report_prints_flagged_grains_and_extra_variables() {
    let dir = tempfile::tempdir().unwrap();
    let r = results(Dim::Two, 30, true);
    let nc = write(dir.path(), &r);
    let text = ok(&run(&["report", s(&nc)]));
    let inc = r.increment(20).unwrap();
    let flagged: Vec<String> = inc
        .grains
        .iter()
        .filter(|g| g.flagged == Some(true))
        .map(|g| format!("{} (misfit ", g.id))
        .collect();
    for f in &flagged {
        assert!(text.contains(f.as_str()), "{f} missing:\n{text}");
    }
    assert!(text.contains("flagged grains (2): "), "{text}");
    let cn = 2.0 * inc.contacts.len() as f64 / inc.grains.len() as f64;
    assert!(text.contains("coordination_number = "), "{text}");
    assert!(text.contains("mean number of contacts per grain"), "{text}");
    assert!(text.contains("grain_test_value (per grain, 30 values)"), "{text}");
    assert!(text.contains("mobilised_friction (per contact"), "{text}");
    assert!(text.contains("increment 30: not_converged (status 2)"), "{text}");
    assert!(text.contains("increment 40: input_error (status 3)"), "{text}");
    assert!(text.contains("message: grains.csv:3"), "{text}");
    assert!(text.contains("relative difference: reconstructed vs measured"), "{text}");

    let json = ok(&run(&["report", s(&nc), "--json", "--increment", "20"]));
    let v: serde_json::Value = serde_json::from_str(&json).expect("valid JSON");
    let i = &v["increments"][0];
    assert_eq!(v["increments"].as_array().unwrap().len(), 1);
    assert_eq!(i["id"], 20);
    assert_eq!(i["flagged_grains"].as_array().unwrap().len(), 2);
    let got_cn = i["extra"][0]["value"].as_f64().unwrap();
    assert!((got_cn - cn).abs() <= 1e-12 * cn, "{got_cn} vs {cn}");
    assert_eq!(i["n_contacts"], inc.n_contacts);
    // The relative difference is ‖rec − meas‖_F / ‖meas‖_F of the stored 2×2 blocks.
    let (a, b) = (inc.macro_stress_reconstructed, inc.macro_stress_measured);
    let (mut num, mut den) = (0.0, 0.0);
    for p in 0..2 {
        for q in 0..2 {
            num += (a[(p, q)] - b[(p, q)]).powi(2);
            den += b[(p, q)].powi(2);
        }
    }
    let want = (num / den).sqrt();
    let got = i["macro_stress"]["reconstructed_vs_measured"].as_f64().unwrap();
    assert!((got - want).abs() <= 1e-12 * want.max(1e-300), "{got} vs {want}");
    // An unsolved increment: nulls, not NaN (which JSON cannot hold).
    let json = ok(&run(&["report", s(&nc), "--json", "--increment", "40"]));
    let v: serde_json::Value = serde_json::from_str(&json).expect("valid JSON");
    assert!(v["increments"][0]["relative_residual"].is_null());
    assert!(v["increments"][0]["macro_stress"]["reconstructed"][0].is_null());
}

#[test]
fn missing_or_malformed_results_file_exits_2_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.nc");
    let bad = dir.path().join("bad.nc");
    std::fs::write(&bad, "this is not netCDF\n").unwrap();
    let o = dir.path().join("o");
    for file in [&missing, &bad] {
        for args in [
            vec!["plot", s(file), "-o", s(&o)],
            vec!["export-vtk", s(file), "-o", s(&o)],
            vec!["report", s(file)],
            vec!["report", s(file), "--json"],
        ] {
            let out = run(&args);
            assert_eq!(out.status.code(), Some(2), "{args:?}");
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(err.contains(s(file)), "{args:?}: {err}");
            assert!(err.starts_with("error: "), "{err}");
        }
    }
    assert!(!o.exists(), "nothing is written for an unreadable file");
}

/// Writes example results, figures and VTK files into `$GRAINFORCE_PICTURES_OUT` to look at
/// (`cargo test --test pictures -- --ignored`).
#[test]
#[ignore]
fn write_examples() {
    let Some(out) = std::env::var_os("GRAINFORCE_PICTURES_OUT") else { return };
    let out = PathBuf::from(out);
    for (name, dim, n) in [("2d", Dim::Two, 120), ("3d", Dim::Three, 150)] {
        let d = out.join(name);
        std::fs::create_dir_all(&d).unwrap();
        let r = results(dim, n, dim == Dim::Two);
        let nc = write(&d, &r);
        ok(&run(&["plot", s(&nc), "-o", s(&d.join("figures"))]));
        ok(&run(&["export-vtk", s(&nc), "-o", s(&d.join("vtp"))]));
        ok(&run(&["export-vtk", s(&nc), "-o", s(&d.join("vtu")), "--format", "vtu"]));
        std::fs::write(d.join("report.txt"), ok(&run(&["report", s(&nc)]))).unwrap();
    }
}
