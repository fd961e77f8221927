//! Labelled volumes read from files: TIFF and HDF5 written by Python's tifffile and h5py (byte
//! order, compression, strips and tiles), the outputs, and bad input.

use std::path::{Path, PathBuf};
use std::process::Command;

use grainforce::fabric::tables::{read_contacts, read_grains};
use grainforce::fabric::volume::phantom;
use grainforce::fabric::volume::source::{Label, LabelVolume};
use grainforce::fabric::volume::{extract_fabric, extract_fabric_from_volume, VolumeError, VolumeFabric, VolumeParams};
use grainforce::fabric::Dim;
use grainforce::tensor::Vec3;
use grainforce::units::InputUnits;

fn params() -> VolumeParams {
    let mut p = VolumeParams::new(6.5e-6);
    p.origin = Vec3::new(1e-3, 2e-3, -3e-3);
    p
}

fn no_progress(_: usize, _: usize) {}

/// Held while a child process is spawned and while an HDF5 file of this process is open. HDF5
/// opens files without `O_CLOEXEC` and locks them with `flock`: a child spawned by another test
/// meanwhile inherits the descriptor and keeps the lock, and the next `H5Fopen` of the file fails
/// with "unable to lock file, errno = 11".
static CHILD_OR_HDF5: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn child_or_hdf5() -> std::sync::MutexGuard<'static, ()> {
    CHILD_OR_HDF5.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs the Python helper into a temporary directory. `None` (with a note) if tifffile or h5py
/// is missing locally; in CI (`CI` set) a missing module is a failure.
fn python_files() -> Option<(tempfile::TempDir, PathBuf)> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/python/make_label_tiff.py");
    let d = tempfile::tempdir().unwrap();
    let out = {
        let _g = child_or_hdf5();
        Command::new("python3").arg(script).arg(d.path()).output()
    };
    match out {
        Ok(o) if o.status.success() => {
            let p = d.path().to_path_buf();
            Some((d, p))
        }
        other => {
            let why = match other {
                Ok(o) => String::from_utf8_lossy(&o.stderr).into_owned(),
                Err(e) => e.to_string(),
            };
            if std::env::var_os("CI").is_some() {
                panic!("the Python helper failed in CI (pip install numpy tifffile h5py): {why}");
            }
            eprintln!("skipping: python3 with numpy, tifffile and h5py is not available ({})", why.lines().last().unwrap_or(""));
            None
        }
    }
}

fn raw<T: Label>(path: &Path, from: fn(&[u8]) -> T, size: usize) -> LabelVolume<T> {
    let b = std::fs::read(path).unwrap();
    LabelVolume { shape: [9, 13, 17], data: b.chunks_exact(size).map(from).collect() }
}

fn same(a: &VolumeFabric, b: &VolumeFabric, what: &str) {
    assert_eq!(a.shape, b.shape, "{what}");
    assert_eq!(a.grains, b.grains, "{what}");
    assert_eq!(a.contacts, b.contacts, "{what}");
    assert!(a.grains.len() >= 5, "{what}: {} grains", a.grains.len());
}

#[test]
fn tifffile_and_h5py_files_read_correctly() {
    let Some((_keep, dir)) = python_files() else { return };
    let p = params();
    let r32 = raw(&dir.join("reference_u32.raw"), |c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]), 4);
    let r16 = raw(&dir.join("reference_u16.raw"), |c| u16::from_le_bytes([c[0], c[1]]), 2);
    let r8 = raw(&dir.join("reference_u8.raw"), |c| c[0], 1);
    let f32_ = extract_fabric_from_volume(&r32, Path::new("ref"), &p, &no_progress).unwrap();
    let f16 = extract_fabric_from_volume(&r16, Path::new("ref"), &p, &no_progress).unwrap();
    let f8 = extract_fabric_from_volume(&r8, Path::new("ref"), &p, &no_progress).unwrap();
    assert!(f32_.grains.iter().any(|g| g.label == 70000), "32-bit labels kept");
    let read = |name: &str, ds: Option<&str>| {
        let mut q = p.clone();
        q.dataset = ds.map(str::to_string);
        extract_fabric(&dir.join(name), &q, &no_progress).unwrap_or_else(|e| panic!("{name}: {e}"))
    };
    for name in ["labels_u16.tif", "labels_u16_zlib.tif", "labels_u16_lzw.tif", "labels_u16_tiled_be.tif"] {
        if !dir.join(name).exists() {
            eprintln!("{name} not written (imagecodecs missing): skipped");
            continue;
        }
        same(&read(name, None), &f16, name);
    }
    same(&read("labels_u8.tif", None), &f8, "u8");
    same(&read("labels_u32.tif", None), &f32_, "u32 zlib strips");
    same(&read("labels_i32.tif", None), &f32_, "i32");
    same(&read("labels.h5", Some("/labels")), &f16, "h5 u16 gzip chunked");
    same(&read("labels.h5", Some("/seg/labels32")), &f32_, "h5 u32 shuffle gzip");
    let f = read("labels.h5", Some("labels"));
    assert_eq!(f.dataset.as_deref(), Some("labels"));

    // Bad HDF5 input names the file and the dataset.
    let err = |name: &str, ds: Option<&str>| {
        let mut q = p.clone();
        q.dataset = ds.map(str::to_string);
        match extract_fabric(&dir.join(name), &q, &no_progress) {
            Err(VolumeError::Input(e)) => e.to_string(),
            other => panic!("{name} {ds:?}: expected an input error, got {other:?}"),
        }
    };
    let m = err("labels.h5", Some("/nope"));
    assert!(m.contains("labels.h5") && m.contains("no dataset '/nope'") && m.contains("labels"), "{m}");
    let m = err("labels.h5", Some("/float"));
    assert!(m.contains("labels.h5") && m.contains("not integer labels"), "{m}");
    let m = err("labels.h5", Some("/flat"));
    assert!(m.contains("labels.h5") && m.contains("2 dimensions"), "{m}");
    let m = err("labels.h5", None);
    assert!(m.contains("labels.h5") && m.contains("--dataset"), "{m}");
    // A dataset asked of a TIFF: a mix-up of files, not ignored.
    let m = err("labels_u16.tif", Some("/labels"));
    assert!(m.contains("labels_u16.tif") && m.contains("a TIFF file") && m.contains("'/labels'"), "{m}");
}

fn phantom_tiff(dir: &Path) -> (PathBuf, Vec<phantom::Sphere>) {
    let s = phantom::random_packing(12, 6.0, 0.1, 34.0, 0.06, 11);
    let path = dir.join("phantom.tif");
    phantom::write_tiff_u16(&path, &s, [34, 34, 34]).unwrap();
    (path, s)
}

#[test]
fn tiff_written_here_matches_memory_and_tables_round_trip() {
    let d = tempfile::tempdir().unwrap();
    let (path, s) = phantom_tiff(d.path());
    let p = params();
    let calls = std::cell::Cell::new((0usize, 0usize));
    let f = extract_fabric(&path, &p, &|a, b| calls.set((a, b))).unwrap();
    assert_eq!(calls.get(), (68, 68), "progress ends at 2 nz");
    let vol = phantom::voxelise::<u16>(&s, [34, 34, 34]);
    let m = extract_fabric_from_volume(&vol, &path, &p, &no_progress).unwrap();
    assert_eq!(f, m);

    // Tables readable by the CSV readers, values in SI.
    let out = d.path().join("fabric");
    f.write_tables(&out).unwrap();
    let units = InputUnits::default();
    let (g, _) = read_grains(&out.join("grains.csv"), Dim::Three, &units).unwrap();
    let c = read_contacts(&out.join("contacts.csv"), Dim::Three, &units).unwrap();
    assert_eq!(g.len(), f.grains.len());
    assert_eq!(c.len(), f.contacts.len());
    for (a, b) in g.iter().zip(&f.grains) {
        assert_eq!(a.id.0, b.label as i64);
        assert!((a.centroid - b.centroid).norm() < 1e-12 * b.centroid.norm());
        assert!((a.volume - b.volume).abs() < 1e-12 * b.volume);
    }
    for (a, b) in c.iter().zip(&f.contacts) {
        assert_eq!(a.id, b.id);
        assert!((a.normal.unwrap() - b.normal).norm() < 1e-12);
        assert!((a.area.unwrap() - b.area).abs() <= 1e-12 * b.area, "contact {}: area {:?} vs {}", b.id, a.area, b.area);
    }
    let text = std::fs::read_to_string(out.join("contacts.csv")).unwrap();
    assert!(text.contains("phantom.tif") && text.contains("voxel_size: 6.5e-6 m"), "provenance header");
    assert!(text.contains("contact,grain_a,grain_b,x,y,z,nx,ny,nz,area,plane_fit"));
    // And as a solver fabric.
    let fab = f.to_fabric(Dim::Three, vec![]).unwrap();
    assert_eq!(fab.contacts.len(), f.contacts.len());
    assert!(f.to_fabric(Dim::Two, vec![]).is_err());

    // HDF5 output.
    let h5 = d.path().join("fabric.h5");
    let _g = child_or_hdf5();
    f.write_h5(&h5).unwrap();
    let file = hdf5_metno::File::open(&h5).unwrap();
    let x: Vec<f64> = file.dataset("grains/x").unwrap().read_raw().unwrap();
    assert_eq!(x.len(), f.grains.len());
    assert_eq!(x[0], f.grains[0].centroid.x);
    let n: Vec<f64> = file.dataset("contacts/nz").unwrap().read_raw().unwrap();
    assert_eq!(n.len(), f.contacts.len());
    let vs: f64 = file.attr("voxel_size_m").unwrap().read_scalar().unwrap();
    assert_eq!(vs, 6.5e-6);
}

fn input_err(r: Result<VolumeFabric, VolumeError>) -> String {
    match r {
        Err(VolumeError::Input(e)) => e.to_string(),
        other => panic!("expected an input error, got {other:?}"),
    }
}

#[test]
fn bad_volumes_are_named() {
    let d = tempfile::tempdir().unwrap();
    let (path, _) = phantom_tiff(d.path());
    // Truncated TIFF: the last pages' data and directories are gone.
    let bytes = std::fs::read(&path).unwrap();
    let cut = d.path().join("cut.tif");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let m = input_err(extract_fabric(&cut, &params(), &no_progress));
    assert!(m.contains("cut.tif") && m.contains("page"), "{m}");

    // A damaged directory: the first page's StripOffsets (tag 273) claims 2³⁰ values (4 GiB,
    // more than the file). Unlimited, the TIFF decoder allocated what a count asked for, and a
    // fuzzed file (one byte of a tag's count) aborted the process on an 88 GB allocation.
    let mut b = bytes.clone();
    assert_eq!(&b[..4], b"II*\0", "a little-endian TIFF");
    let ifd = u32::from_le_bytes(b[4..8].try_into().unwrap()) as usize;
    let n = u16::from_le_bytes(b[ifd..ifd + 2].try_into().unwrap()) as usize;
    let entry = (0..n).map(|k| ifd + 2 + 12 * k).find(|&e| u16::from_le_bytes(b[e..e + 2].try_into().unwrap()) == 273).expect("StripOffsets");
    b[entry + 4..entry + 8].copy_from_slice(&(1u32 << 30).to_le_bytes());
    let huge = d.path().join("huge_count.tif");
    std::fs::write(&huge, &b).unwrap();
    let m = input_err(extract_fabric(&huge, &params(), &no_progress));
    assert!(m.contains("huge_count.tif") && m.contains("damaged"), "{m}");

    // Floating-point pixels: a reconstruction, not labels.
    let fl = d.path().join("float.tif");
    {
        let f = std::fs::File::create(&fl).unwrap();
        let mut enc = tiff::encoder::TiffEncoder::new(f).unwrap();
        for _ in 0..3 {
            enc.write_image::<tiff::encoder::colortype::Gray32Float>(4, 4, &[0.5f32; 16]).unwrap();
        }
    }
    let m = input_err(extract_fabric(&fl, &params(), &no_progress));
    assert!(m.contains("float.tif") && m.contains("not integer labels"), "{m}");

    // RGB pixels.
    let rgb = d.path().join("rgb.tif");
    {
        let f = std::fs::File::create(&rgb).unwrap();
        let mut enc = tiff::encoder::TiffEncoder::new(f).unwrap();
        enc.write_image::<tiff::encoder::colortype::RGB8>(2, 2, &[1u8; 12]).unwrap();
    }
    let m = input_err(extract_fabric(&rgb, &params(), &no_progress));
    assert!(m.contains("rgb.tif") && m.contains("one integer sample"), "{m}");

    // Not an image at all.
    let txt = d.path().join("labels.csv");
    std::fs::write(&txt, "grain,x\n").unwrap();
    let m = input_err(extract_fabric(&txt, &params(), &no_progress));
    assert!(m.contains("labels.csv") && m.contains("not a TIFF or HDF5"), "{m}");
    let m = input_err(extract_fabric(&d.path().join("missing.tif"), &params(), &no_progress));
    assert!(m.contains("missing.tif") && m.contains("cannot read"), "{m}");

    // Voxel size zero or missing.
    for (v, needle) in [(0.0, "is zero"), (f64::NAN, "is missing"), (-1e-6, "not a positive length")] {
        let m = input_err(extract_fabric(&path, &VolumeParams::new(v), &no_progress));
        assert!(m.contains("phantom.tif") && m.contains(needle) && m.contains("--voxel-size"), "{m}");
    }
    // Platen label 0.
    let mut p = params();
    p.platen_labels = vec![(0, "top".into())];
    let m = input_err(extract_fabric(&path, &p, &no_progress));
    assert!(m.contains("pore space"), "{m}");
}

/// LZW (with horizontal predictor), PackBits, Deflate and BigTIFF, written by the `tiff` crate:
/// the decoder paths tifffile does not exercise without imagecodecs.
#[test]
fn compressed_and_bigtiff_pages_decode_identically() {
    use tiff::encoder::{colortype::Gray16, Compression, DeflateLevel, TiffEncoder};
    use tiff::tags::Predictor;
    let d = tempfile::tempdir().unwrap();
    let s = phantom::random_packing(10, 5.0, 0.1, 28.0, 0.06, 5);
    let shape = [28, 28, 28];
    let vol = phantom::voxelise::<u16>(&s, shape);
    let p = params();
    let want = extract_fabric_from_volume(&vol, Path::new("mem"), &p, &no_progress).unwrap();
    let n2 = 28 * 28;
    let write = |name: &str, c: Compression, pred: Predictor, big: bool| -> PathBuf {
        let path = d.path().join(name);
        let f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        if big {
            let mut e = TiffEncoder::new_big(f).unwrap().with_compression(c).with_predictor(pred);
            for k in 0..28 {
                e.write_image::<Gray16>(28, 28, &vol.data[k * n2..(k + 1) * n2]).unwrap();
            }
        } else {
            let mut e = TiffEncoder::new(f).unwrap().with_compression(c).with_predictor(pred);
            for k in 0..28 {
                e.write_image::<Gray16>(28, 28, &vol.data[k * n2..(k + 1) * n2]).unwrap();
            }
        }
        path
    };
    for (name, c, pred, big) in [
        ("lzw.tif", Compression::Lzw, Predictor::Horizontal, false),
        ("packbits.tif", Compression::Packbits, Predictor::None, false),
        ("deflate_big.tif", Compression::Deflate(DeflateLevel::Balanced), Predictor::None, true),
    ] {
        let path = write(name, c, pred, big);
        let f = extract_fabric(&path, &p, &no_progress).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(f.grains, want.grains, "{name}");
        assert_eq!(f.contacts, want.contacts, "{name}");
    }
}

#[test]
fn cli_area_correction_flag() {
    // `grainforce fabric` writes the library's areas: curvature-corrected by default, face counts
    // with --no-area-correction.
    let d = tempfile::tempdir().unwrap();
    let (path, _) = phantom_tiff(d.path());
    let units = InputUnits::default();
    for (flag, correct) in [(None, true), (Some("--no-area-correction"), false)] {
        let out = d.path().join(format!("out_{correct}"));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_grainforce"));
        cmd.arg("fabric").arg(&path).args(["--voxel-size", "6.5um", "--origin", "1e-3,2e-3,-3e-3", "-q", "-o"]).arg(&out);
        if let Some(f) = flag {
            cmd.arg(f);
        }
        let st = {
            let _g = child_or_hdf5();
            cmd.output().unwrap()
        };
        assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
        let mut p = params();
        p.area_curvature_correction = correct;
        let lib = extract_fabric(&path, &p, &no_progress).unwrap();
        let c = read_contacts(&out.join("contacts.csv"), Dim::Three, &units).unwrap();
        assert_eq!(c.len(), lib.contacts.len());
        assert!(!c.is_empty());
        for (a, b) in c.iter().zip(&lib.contacts) {
            assert!((a.area.unwrap() - b.area).abs() <= 1e-12 * b.area, "{flag:?}: contact {}: {:?} vs {}", b.id, a.area, b.area);
        }
        let sum: f64 = lib.contacts.iter().map(|c| c.area).sum();
        let raw: f64 = lib.contacts.iter().map(|c| c.faces as f64 * 6.5e-6 * 6.5e-6 / c.normal.abs().sum()).sum();
        if correct {
            assert!(sum < 0.9 * raw, "the correction removes the ring: {sum} vs {raw}");
        } else {
            assert!((sum - raw).abs() < 1e-9 * raw);
        }
    }
}

/// Writes `vol` as a 16-bit multi-page TIFF, one page per z-slice.
fn write_tiff(path: &Path, vol: &LabelVolume<u16>) {
    let [nz, ny, nx] = vol.shape;
    let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut e = tiff::encoder::TiffEncoder::new(f).unwrap();
    for k in 0..nz {
        e.write_image::<tiff::encoder::colortype::Gray16>(nx as u32, ny as u32, &vol.data[k * ny * nx..(k + 1) * ny * nx]).unwrap();
    }
}

/// Runs `grainforce ARGS` (under the HDF5 lock); returns (exit code, stdout, stderr).
fn grainforce(args: &[&std::ffi::OsStr]) -> (i32, String, String) {
    let _g = child_or_hdf5();
    let o = Command::new(env!("CARGO_BIN_EXE_grainforce")).args(args).output().unwrap();
    (o.status.code().unwrap_or(-1), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

macro_rules! os {
    ($($a:expr),* $(,)?) => { &[$(std::ffi::OsStr::new($a)),*] };
}

#[test]
fn bounding_boxes_of_a_phantom_with_known_extents() {
    // Two balls with integer centres (their extreme voxels are centre ± ⌊R⌋ on each axis), a box
    // and a one-voxel grain, none touching another or the domain faces.
    let s = [
        phantom::Sphere { label: 1, centre: Vec3::new(10.0, 12.0, 14.0), radius: 5.3 },
        phantom::Sphere { label: 2, centre: Vec3::new(20.0, 19.0, 14.0), radius: 4.6 },
    ];
    let shape = [30, 30, 30];
    let mut vol = phantom::voxelise::<u16>(&s, shape);
    let at = |k: usize, j: usize, i: usize| (k * 30 + j) * 30 + i;
    for k in 20..26 {
        for j in 3..7 {
            for i in 22..27 {
                vol.data[at(k, j, i)] = 3;
            }
        }
    }
    vol.data[at(2, 25, 3)] = 4;
    // (label, lowest and highest voxel index (i, j, k)).
    let known: [(u32, [usize; 3], [usize; 3]); 4] = [(1, [5, 7, 9], [15, 17, 19]), (2, [16, 15, 10], [24, 23, 18]), (3, [22, 3, 20], [26, 6, 25]), (4, [3, 25, 2], [3, 25, 2])];
    let p = params();
    let f = extract_fabric_from_volume(&vol, Path::new("mem"), &p, &no_progress).unwrap();
    assert_eq!(f.grains.len(), 4);
    assert!(f.grains.iter().all(|g| !g.cut()));
    let (h, o) = (p.voxel_size, p.origin);
    for ((label, lo, hi), g) in known.iter().zip(&f.grains) {
        assert_eq!((g.label, g.bbox_min, g.bbox_max), (*label, *lo, *hi));
        let (a, b) = g.bounding_box(h, o);
        for d in 0..3 {
            // The outer faces of the extreme voxels, half a voxel beyond their centres.
            assert!((a[d] - (o[d] + (lo[d] as f64 - 0.5) * h)).abs() < 1e-15, "grain {label} axis {d}: {a:?}");
            assert!((b[d] - (o[d] + (hi[d] as f64 + 0.5) * h)).abs() < 1e-15, "grain {label} axis {d}: {b:?}");
        }
    }
    let (a, b) = f.grains[3].bounding_box(h, o);
    assert!(((b - a) - Vec3::repeat(h)).norm() < 1e-18, "a one-voxel grain's box is its voxel");

    // In grains.csv and fabric.h5 as written by `grainforce fabric`, in metres.
    let d = tempfile::tempdir().unwrap();
    let tif = d.path().join("boxes.tif");
    write_tiff(&tif, &vol);
    let (csv, h5) = (d.path().join("csv"), d.path().join("h5"));
    for (out, fmt) in [(&csv, "csv"), (&h5, "h5")] {
        let (code, _, err) = grainforce(os![
            "fabric", &tif, "--voxel-size", "6.5um", "--origin", "1e-3,2e-3,-3e-3", "--format", fmt, "-q", "-o", out
        ]);
        assert_eq!(code, 0, "{err}");
    }
    let text = std::fs::read_to_string(csv.join("grains.csv")).unwrap();
    let mut rows = text.lines().filter(|l| !l.starts_with('#'));
    let header: Vec<&str> = rows.next().unwrap().split(',').collect();
    assert_eq!(header, ["grain", "x", "y", "z", "volume", "radius", "cut", "voxels", "xmin", "ymin", "zmin", "xmax", "ymax", "zmax"]);
    let _g = child_or_hdf5();
    let file = hdf5_metno::File::open(h5.join("fabric.h5")).unwrap();
    for (row, g) in rows.zip(&f.grains) {
        let v: Vec<f64> = row.split(',').skip(8).map(|x| x.parse().unwrap()).collect();
        let (a, b) = g.bounding_box(h, o);
        assert_eq!(v, [a.x, a.y, a.z, b.x, b.y, b.z], "grain {}", g.label);
    }
    for (d, name) in ["xmin", "ymin", "zmin", "xmax", "ymax", "zmax"].iter().enumerate() {
        let ds = file.dataset(&format!("grains/{name}")).unwrap();
        let v: Vec<f64> = ds.read_raw().unwrap();
        let want: Vec<f64> = f.grains.iter().map(|g| g.bounding_box(h, o)).map(|(a, b)| if d < 3 { a[d] } else { b[d - 3] }).collect();
        assert_eq!(v, want, "{name}");
        let u: hdf5_metno::types::VarLenUnicode = ds.attr("units").unwrap().read_scalar().unwrap();
        assert_eq!(u.as_str(), "m");
    }
    drop(file);
    // Every reader of grains tables takes the file: the tables reader, `solve`'s dimension check.
    let (g, _) = read_grains(&csv.join("grains.csv"), Dim::Three, &InputUnits::default()).unwrap();
    assert_eq!(g.len(), 4);
    assert_eq!(grainforce::campaign::increment::detect_dim(&csv.join("grains.csv")), Dim::Three);
}

#[test]
fn every_numeric_dataset_of_fabric_h5_has_units() {
    let d = tempfile::tempdir().unwrap();
    let (path, _) = phantom_tiff(d.path());
    let f = extract_fabric(&path, &params(), &no_progress).unwrap();
    let h5 = d.path().join("fabric.h5");
    let _g = child_or_hdf5();
    f.write_h5(&h5).unwrap();
    let file = hdf5_metno::File::open(&h5).unwrap();
    let mut seen = 0;
    for group in ["grains", "contacts"] {
        let g = file.group(group).unwrap();
        for name in g.member_names().unwrap() {
            let ds = g.dataset(&name).unwrap();
            let is_text = matches!(ds.dtype().unwrap().to_descriptor().unwrap(), hdf5_metno::types::TypeDescriptor::VarLenUnicode);
            let u = ds.attr("units").ok().map(|a| a.read_scalar::<hdf5_metno::types::VarLenUnicode>().unwrap().as_str().to_string());
            if is_text {
                assert_eq!(u, None, "{group}/{name}: names have no unit");
                continue;
            }
            let want = match name.as_str() {
                "x" | "y" | "z" | "radius" | "xmin" | "ymin" | "zmin" | "xmax" | "ymax" | "zmax" => "m",
                "volume" => "m^3",
                "area" => "m^2",
                "second_moment" => "m^5",
                "plane_fit" => "degree",
                _ => "1",
            };
            assert_eq!(u.as_deref(), Some(want), "{group}/{name}");
            seen += 1;
        }
    }
    // grains: 14 columns and second_moment; contacts: 12 numeric columns and the boundary names.
    assert_eq!(seen, 15 + 12);
}

#[test]
fn fabric_h5_written_by_the_cli_loads_as_a_manifest_fabric() {
    use grainforce::campaign::load::load_increment;
    use grainforce::campaign::manifest::Manifest;
    let d = tempfile::tempdir().unwrap();
    // 27 spheres of a cubic lattice, the outer ones through the domain faces.
    let path = d.path().join("lattice.tif");
    phantom::write_tiff_u16(&path, &phantom::cubic_lattice(3, 6.0, 0.6, Vec3::repeat(5.7)), [34, 34, 34]).unwrap();
    let (csv, h5) = (d.path().join("csv"), d.path().join("h5"));
    // Every face a boundary, named as the face, so that there are boundary contacts (text names).
    let faces = ["xmin", "xmax", "ymin", "ymax", "zmin", "zmax"];
    let bflags: Vec<String> = faces.iter().map(|f| format!("{f}={f}")).collect();
    for (out, fmt) in [(&csv, "csv"), (&h5, "h5")] {
        let mut args: Vec<&std::ffi::OsStr> = os!["fabric", &path, "--voxel-size", "6.5um", "--format", fmt, "-q", "-o", out].to_vec();
        for b in &bflags {
            args.extend(os!["--boundary", b]);
        }
        let (code, _, err) = grainforce(&args);
        assert_eq!(code, 0, "{err}");
    }
    let lib = {
        let mut p = VolumeParams::new(6.5e-6);
        p.domain_boundaries = faces.iter().map(|f| (f.parse().unwrap(), f.to_string())).collect();
        extract_fabric(&path, &p, &no_progress).unwrap()
    };
    assert!(lib.contacts.iter().any(|c| matches!(c.partner, grainforce::fabric::volume::VolumePartner::Boundary(_))));
    // One stress per grain, so that `run` solves.
    let mut st = String::from("grain,sxx,syy,szz,syz,sxz,sxy\n");
    for g in &lib.grains {
        st += &format!("{},-1e6,-2e6,-1.5e6,1e5,0,-2e5\n", g.label);
    }
    std::fs::write(d.path().join("s.csv"), st).unwrap();
    let mut head = String::from("[campaign]\nname = \"rt\"\ndimensions = 3\nlength_unit = \"m\"\nstress_unit = \"Pa\"\nforce_unit = \"N\"\n");
    for (k, f) in faces.iter().enumerate() {
        let mut n = [0.0; 3];
        n[k / 2] = if k % 2 == 0 { -1.0 } else { 1.0 };
        head += &format!("\n[[boundary]]\nname = \"{f}\"\nnormal = {n:?}\nsmooth = true\n");
    }
    let tables = d.path().join("tables.toml");
    std::fs::write(&tables, format!("{head}\n[[increment]]\nid = 0\ngrains = \"csv/grains.csv\"\ncontacts = \"csv/contacts.csv\"\nstress = \"s.csv\"\n")).unwrap();
    let hdf = d.path().join("hdf5.toml");
    std::fs::write(&hdf, format!("{head}\n[[increment]]\nid = 0\nfabric = \"h5/fabric.h5\"\nstress = \"s.csv\"\n")).unwrap();

    let load = |p: &Path| {
        let _g = child_or_hdf5();
        let m = Manifest::read(p).unwrap();
        load_increment(&m, &m.increments[0]).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    };
    let (a, b) = (load(&tables), load(&hdf));
    assert_eq!(a.fabric.grains, b.fabric.grains);
    assert_eq!(a.fabric.contacts, b.fabric.contacts);
    assert_eq!(a.fabric.boundaries, b.fabric.boundaries);
    assert_eq!(b.fabric.grains.len(), lib.grains.len());
    assert_eq!(b.fabric.contacts.len(), lib.contacts.len());
    for (c, v) in b.fabric.contacts.iter().zip(&lib.contacts) {
        assert_eq!((c.id, c.point, c.area), (v.id, v.point, Some(v.area)));
    }

    // `check` and `run` on both give the same counts and forces.
    let mut reports = Vec::new();
    for (m, name) in [(&tables, "tables"), (&hdf, "hdf5")] {
        let (code, out, err) = grainforce(os!["check", m]);
        assert_eq!(code, 0, "check {name}: {out}{err}");
        let nc = d.path().join(format!("{name}.nc"));
        let (code, _, err) = grainforce(os!["run", m, "-q", "-o", &nc]);
        if code != 0 {
            let (_, rep, _) = grainforce(os!["report", &nc]);
            panic!("run {name}: {err}\n{rep}");
        }
        let (code, rep, err) = grainforce(os!["report", &nc, "--json"]);
        assert_eq!(code, 0, "report {name}: {err}");
        let strip = |s: &str| s.lines().filter(|l| !l.contains(".toml") && !l.contains(".nc") && !l.contains(".csv") && !l.contains(".h5")).collect::<Vec<_>>().join("\n");
        reports.push((strip(&out), strip(&rep)));
    }
    assert_eq!(reports[0].0, reports[1].0, "check");
    assert_eq!(reports[0].1, reports[1].1, "report of run");
    assert!(reports[0].1.contains(&format!("{}", lib.contacts.len())), "{}", reports[0].1);
}

#[test]
fn fabric_h5_of_the_earlier_layout_still_loads() {
    // `grainforce fabric --format h5` used to write /grains/label and /contacts/{id, grain_b as
    // text}: files written then are read as the tables layout.
    use grainforce::fabric::h5tables::read_h5_fabric;
    use grainforce::fabric::Boundary;
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("old.h5");
    let _g = child_or_hdf5();
    let write = |p: &Path, labels: [u32; 2], ids: [i64; 2]| {
        use hdf5_metno::types::VarLenUnicode;
        let f = hdf5_metno::File::create(p).unwrap();
        let g = f.create_group("grains").unwrap();
        g.new_dataset_builder().with_data(&labels[..]).create("label").unwrap();
        for (c, v) in [("x", [0.0, 2e-5]), ("y", [0.0, 0.0]), ("z", [0.0, 0.0]), ("volume", [1e-15, 1e-15]), ("radius", [6e-6, 6e-6])] {
            g.new_dataset_builder().with_data(&v[..]).create(c).unwrap();
        }
        g.new_dataset_builder().with_data(&[100u64, 100][..]).create("voxels").unwrap();
        g.new_dataset::<f64>().shape((2, 3, 3)).create("second_moment").unwrap().write_raw(&[0.0; 18][..]).unwrap();
        let c = f.create_group("contacts").unwrap();
        c.new_dataset_builder().with_data(&ids[..]).create("id").unwrap();
        c.new_dataset_builder().with_data(&[3u32, 8][..]).create("grain_a").unwrap();
        let gb: Vec<VarLenUnicode> = ["8", "top"].iter().map(|s| s.parse().unwrap()).collect();
        c.new_dataset_builder().with_data(&gb[..]).create("grain_b").unwrap();
        for (n, v) in [("x", [1e-5, 2e-5]), ("y", [0.0, 0.0]), ("z", [0.0, 6e-6]), ("nx", [1.0, 0.0]), ("ny", [0.0, 0.0]), ("nz", [0.0, 1.0]), ("area", [1e-11, 2e-11]), ("plane_fit", [1.0, 0.0])] {
            c.new_dataset_builder().with_data(&v[..]).create(n).unwrap();
        }
        c.new_dataset_builder().with_data(&[10u64, 20][..]).create("faces").unwrap();
    };
    write(&p, [3, 8], [0, 1]);
    let top = Boundary { name: "top".into(), normal: Vec3::z(), smooth: false, total_force: None, area: None };
    let f = read_h5_fabric(&p, Dim::Three, &InputUnits::default(), vec![top.clone()], Path::new("b")).unwrap();
    assert_eq!(f.grains.iter().map(|g| g.id.0).collect::<Vec<_>>(), vec![3, 8]);
    assert_eq!(f.contacts.len(), 2);
    assert!(matches!(f.contacts[0].b, grainforce::fabric::Partner::Grain(1)));
    assert!(matches!(f.contacts[1].b, grainforce::fabric::Partner::Boundary(0)));
    assert_eq!(f.contacts[1].area, Some(2e-11));
    // A repeated grain label or contact id: the error names the rows (HDF5 tables have no lines).
    for (labels, ids, needle) in [([3, 3], [0, 1], "grain 3 appears twice (rows 0 and 1 of the table, from 0)"), ([3, 8], [5, 5], "contact 5 appears twice (rows 0 and 1 of the table, from 0)")] {
        let dup = d.path().join("dup.h5");
        write(&dup, labels, ids);
        let e = read_h5_fabric(&dup, Dim::Three, &InputUnits::default(), vec![top.clone()], Path::new("b")).unwrap_err().to_string();
        assert!(e.contains("dup.h5") && e.contains(needle), "{e}");
    }
}

#[test]
fn cli_voxel_size_missing_or_zero_names_the_labels_file() {
    let d = tempfile::tempdir().unwrap();
    let (path, _) = phantom_tiff(d.path());
    let out = d.path().join("o");
    for (extra, needle) in [
        (&[][..], "no voxel size"),
        (&["--voxel-size", "0um"][..], "the voxel size must be a positive length"),
        (&["--voxel-size", "6.5 furlong"][..], "cannot read the length"),
    ] {
        let mut args: Vec<&std::ffi::OsStr> = os!["fabric", &path, "-o", &out].to_vec();
        args.extend(extra.iter().map(std::ffi::OsStr::new));
        let (code, _, err) = grainforce(&args);
        assert_eq!(code, 2, "{extra:?}: {err}");
        assert!(err.contains(&path.display().to_string()) && err.contains(needle) && err.contains("--voxel-size 6.5um") || needle == "cannot read the length" && err.contains("phantom.tif") && err.contains(needle), "{extra:?}: {err}");
    }
}

#[test]
fn h5py_lzf_dataset_names_the_missing_filter() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("lzf.h5");
    let script = "import sys, h5py, numpy as np\nv = np.zeros((8, 8, 8), np.uint16); v[2:5, 2:5, 2:5] = 7\nwith h5py.File(sys.argv[1], 'w') as f:\n    f.create_dataset('labels', data=v, chunks=(4, 8, 8), compression='lzf')\n";
    let out = {
        let _g = child_or_hdf5();
        Command::new("python3").args(["-c", script]).arg(&p).output()
    };
    match out {
        Ok(o) if o.status.success() => {}
        other => {
            if std::env::var_os("CI").is_some() {
                panic!("h5py is needed in CI: {other:?}");
            }
            eprintln!("skipping: python3 with h5py is not available");
            return;
        }
    }
    let _g = child_or_hdf5();
    if hdf5_metno::filters::lzf_available() {
        eprintln!("skipping: this HDF5 has the lzf filter");
        return;
    }
    let mut q = params();
    q.dataset = Some("/labels".into());
    let m = input_err(extract_fabric(&p, &q, &no_progress));
    assert!(m.contains("lzf.h5") && m.contains("/labels") && m.contains("lzf (filter id 32000)") && m.contains("compression=\"gzip\"") && m.contains("plugin"), "{m}");
    assert!(!m.contains("can't open directory"), "{m}");
    // The tables reader says the same of a column.
    drop(_g);
    let t = d.path().join("tables.h5");
    let script = "import sys, h5py, numpy as np\nwith h5py.File(sys.argv[1], 'w') as f:\n    g = f.create_group('grains'); g.create_dataset('grain', data=np.arange(3), chunks=(3,), compression='lzf')\n    [g.create_dataset(c, data=np.ones(3)) for c in ('x', 'y', 'z', 'volume')]\n";
    {
        let _g = child_or_hdf5();
        assert!(Command::new("python3").args(["-c", script]).arg(&t).status().unwrap().success());
    }
    let _g = child_or_hdf5();
    let e = grainforce::fabric::h5tables::read_h5_fabric(&t, Dim::Three, &InputUnits::default(), vec![], Path::new("b")).unwrap_err().to_string();
    assert!(e.contains("tables.h5") && e.contains("grains/grain") && e.contains("lzf"), "{e}");
}
