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
