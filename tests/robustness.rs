//! Robustness of every text reader (issue 7): malformed input is rejected with a message that
//! names the file, the line and the column or grain; no input, random or mutated, makes a reader
//! (or the `grainforce solve` binary) panic.
//!
//! - `malformed_inputs_are_located`: one case per kind of malformed input the issue lists that
//!   applies to the readers that exist, each asserting file, line and column/grain in the message.
//! - `prop_*`: proptest; random bytes and random mutations (byte flips, line deletions and
//!   duplications, field swaps, truncation, numbers replaced by NaN/1e308/-0/huge ints/empty, BOM,
//!   CRLF, very long lines) of the real fixture files in `../shared/fixtures` and of small valid
//!   tables never panic, and every error names the file. `PROPTEST_CASES` raises the case count.
//! - `binary_*`: the `grainforce solve` binary on mutated inputs exits 2 (never 101 = panic)
//!   with a message naming the file.
//!
//! The fuzz targets in `fuzz/` drive the same readers under libFuzzer (see docs/robustness.md).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::process::Command;

use grainforce::constitutive::{Material, UnitCell};
use grainforce::error::InputError;
use grainforce::fabric::tables::{read_boundaries, read_contacts, read_grains, read_increment, read_stress, Table};
use grainforce::fabric::{Boundary, Dim};
use grainforce::strain::{read_hexrd, read_imaged11_map, read_midas, read_strain, read_strain_table, ReadOptions, StrainFormat};
use grainforce::tensor::Vec3;
use grainforce::units::{InputUnits, LengthUnit};
use proptest::prelude::*;

// ---------------------------------------------------------------------------------------------
// Inputs
// ---------------------------------------------------------------------------------------------

/// `../shared/fixtures` beside the checkout (or `$GRAINFORCE_FIXTURES`).
fn fixtures() -> PathBuf {
    std::env::var("GRAINFORCE_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/fixtures")))
}

fn fixture(rel: &str) -> Vec<u8> {
    let p = fixtures().join(rel);
    std::fs::read(&p).unwrap_or_else(|e| panic!("fixture {}: {e} (set GRAINFORCE_FIXTURES)", p.display()))
}

const GRAINS: &str = "# grains\ngrain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n3,0,1,0,2\n";
const CONTACTS: &str = "contact,grain_a,grain_b,x,y,z,nx,ny,nz,area,fx,fy,fz\n1,1,2,0.5,0,0,1,0,0,0.1,,,\n2,1,3,0,0.5,0,0,1,0,,,,\n3,3,top,0,1.5,0,0,1,0,,,,\n";
const STRESS: &str = "grain,sxx,syy,szz,syz,sxz,sxy,std\n1,-1,-2,-3,0.1,0.2,0.3,0.01\n2,-1,0,0,0,0,0,\n";
const BOUNDARIES: &str = "[[boundary]]\nname = \"top\"\nnormal = [0, 1, 0]\nsmooth = true\ntotal_force = [0, -1, 0]\narea = 4.0\n";
const STRAIN_TABLE: &str = "grain,x,y,z,exx,eyy,ezz,eyz,exz,exy,std\n1,0,0,0,1e-3,0,0,0,0,0,1e-5\n2,1,2,3,0,-1e-3,0,2e-4,0,0,\n";
const MATERIAL: &str = "[material]\nmodel = \"isotropic\"\nyoungs_modulus = 70\npoisson_ratio = 0.25\nstress_unit = \"GPa\"\n";
const MATERIAL_CRYSTAL: &str = "model = \"crystal\"\nsymmetry = \"trigonal\"\nstress_unit = \"GPa\"\ncrystal_frame = \"hexrd\"\nreference_cell = [4.9, 4.9, 5.4, 90, 90, 120]\n[stiffness]\nc11 = 86.74\nc12 = 6.99\nc13 = 11.91\nc14 = -17.91\nc33 = 107.2\nc44 = 57.94\n";

fn boundaries() -> Vec<Boundary> {
    vec![Boundary { name: "top".into(), normal: Vec3::y(), smooth: true, total_force: None, area: None }]
}

fn strain_options() -> ReadOptions {
    ReadOptions {
        length_unit: Some(LengthUnit::Um),
        reference_cell: Some(UnitCell([5.77, 5.77, 5.77, 90.0, 90.0, 90.0])),
        ..ReadOptions::default()
    }
}

/// Every text reader, by the file it reads.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Reader {
    Grains,
    Contacts,
    /// `stress.csv` against the fabric of [`GRAINS`]/[`CONTACTS`].
    Stress,
    Boundaries,
    /// `grains.csv` read with the valid contacts (validation of references, ids, volumes).
    IncrementGrains,
    /// `contacts.csv` read with the valid grains (validation of references, normals).
    IncrementContacts,
    Hexrd,
    Imaged11,
    Midas,
    StrainTable,
    Material,
    /// A bare [`Table`] with the grains columns, from bytes in memory.
    TableBytes,
}

const ALL_READERS: [Reader; 12] = [
    Reader::Grains,
    Reader::Contacts,
    Reader::Stress,
    Reader::Boundaries,
    Reader::IncrementGrains,
    Reader::IncrementContacts,
    Reader::Hexrd,
    Reader::Imaged11,
    Reader::Midas,
    Reader::StrainTable,
    Reader::Material,
    Reader::TableBytes,
];

impl Reader {
    fn file_name(self) -> &'static str {
        match self {
            Reader::Grains | Reader::IncrementGrains | Reader::TableBytes => "grains.csv",
            Reader::Contacts | Reader::IncrementContacts => "contacts.csv",
            Reader::Stress => "stress.csv",
            Reader::Boundaries => "boundaries.toml",
            Reader::Hexrd => "grains.out",
            Reader::Imaged11 => "grains.map",
            Reader::Midas => "Grains.csv",
            Reader::StrainTable => "strain.csv",
            Reader::Material => "material.toml",
        }
    }

    /// A valid input for this reader, the seed of the mutations.
    fn valid(self) -> Vec<u8> {
        match self {
            Reader::Grains | Reader::IncrementGrains | Reader::TableBytes => GRAINS.into(),
            Reader::Contacts | Reader::IncrementContacts => CONTACTS.into(),
            Reader::Stress => STRESS.into(),
            Reader::Boundaries => BOUNDARIES.into(),
            Reader::Hexrd => fixture("hexrd/ruby-multi-dexelas.grains.out"),
            Reader::Imaged11 => fixture("imaged11/eu3.map"),
            Reader::Midas => fixture("midas/GrainsSim.csv"),
            Reader::StrainTable => STRAIN_TABLE.into(),
            Reader::Material => MATERIAL.into(),
        }
    }

    /// Writes `data` as this reader's file in `dir` (the other files of an increment are the
    /// valid ones) and reads it.
    fn run(self, dir: &Path, data: &[u8]) -> Result<(), InputError> {
        let p = dir.join(self.file_name());
        std::fs::write(&p, data).unwrap();
        let si = InputUnits::default();
        let other = |name: &str, text: &str| {
            let q = dir.join(name);
            std::fs::write(&q, text).unwrap();
            q
        };
        match self {
            Reader::Grains => read_grains(&p, Dim::Three, &si).map(drop),
            Reader::Contacts => read_contacts(&p, Dim::Three, &si).map(drop),
            Reader::Stress => {
                let g = other("valid_grains.csv", GRAINS);
                let c = other("valid_contacts.csv", CONTACTS);
                let (f, _) = read_increment(&g, &c, None, boundaries(), Path::new("b.toml"), Dim::Three, &si).unwrap();
                read_stress(&p, &f, &si).map(drop)
            }
            Reader::Boundaries => read_boundaries(&p, Dim::Three, &si).map(drop),
            Reader::IncrementGrains => {
                let c = other("valid_contacts.csv", CONTACTS);
                read_increment(&p, &c, None, boundaries(), Path::new("b.toml"), Dim::Three, &si).map(drop)
            }
            Reader::IncrementContacts => {
                let g = other("valid_grains.csv", GRAINS);
                read_increment(&g, &p, None, boundaries(), Path::new("b.toml"), Dim::Three, &si).map(drop)
            }
            Reader::Hexrd => read_hexrd(&p, &strain_options()).map(drop),
            Reader::Imaged11 => read_imaged11_map(&p, &strain_options()).map(drop),
            Reader::Midas => read_midas(&p, &strain_options()).map(drop),
            Reader::StrainTable => read_strain_table(&p, Dim::Three, &si).map(drop),
            Reader::Material => {
                // Both entry points: the in-memory one (on valid UTF-8) and the file one.
                if let Ok(text) = std::str::from_utf8(data) {
                    let _ = Material::from_toml(&p, text);
                }
                Material::read(&p).map(drop)
            }
            Reader::TableBytes => Table::from_bytes(&p, data, &["grain", "x", "y", "z", "volume"], &["radius"]).map(drop),
        }
    }
}

/// Runs `reader` on `data`, failing (not panicking out of proptest's shrinker unseen) if it
/// panics or returns an error that does not name its file.
fn check_no_panic(reader: Reader, dir: &Path, data: &[u8]) -> Result<(), TestCaseError> {
    let out = catch_unwind(AssertUnwindSafe(|| reader.run(dir, data)));
    match out {
        Err(_) => Err(TestCaseError::fail(format!("{reader:?} panicked on {:?}", String::from_utf8_lossy(data)))),
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => {
            let msg = e.to_string();
            prop_assert!(msg.contains(reader.file_name()), "{reader:?}: error does not name the file: {msg}");
            Ok(())
        }
    }
}

// ---------------------------------------------------------------------------------------------
// (a) One malformed input per case of issue 7
// ---------------------------------------------------------------------------------------------

/// One malformed input and what its message must say.
struct Case {
    /// The item.
    what: &'static str,
    reader: Reader,
    text: &'static str,
    /// The line the error must carry (`None` only where there is no line to name: a missing
    /// file, a missing key).
    line: Option<usize>,
    /// Texts the message must contain: the column, key or grain, and what was found.
    needles: &'static [&'static str],
}

const CASES: &[Case] = &[
    Case { what: "missing column", reader: Reader::Grains, text: "grain,x,y,volume\n1,0,0,1\n", line: Some(1), needles: &["missing column z"] },
    Case { what: "missing column after comments", reader: Reader::Grains, text: "# a\n# b\ngrain,x,y,volume\n1,0,0,1\n", line: Some(3), needles: &["missing column z"] },
    Case { what: "extra column", reader: Reader::Grains, text: "grain,x,y,z,volume,colour\n1,0,0,0,1,red\n", line: Some(1), needles: &["column 'colour'", "unknown column"] },
    Case { what: "missing field in a row", reader: Reader::Grains, text: "grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0\n", line: Some(3), needles: &["4 fields where the header has 5"] },
    Case { what: "extra field in a row", reader: Reader::Grains, text: "grain,x,y,z,volume\n1,0,0,0,1,7\n", line: Some(2), needles: &["6 fields where the header has 5"] },
    Case { what: "non-numeric value", reader: Reader::Grains, text: "grain,x,y,z,volume\n1,0,0,0,1\n2,abc,0,0,1\n", line: Some(3), needles: &["column 'x'", "'abc' is not a number"] },
    Case { what: "NaN", reader: Reader::Grains, text: "grain,x,y,z,volume\n1,0,0,0,1\n2,NaN,0,0,1\n", line: Some(3), needles: &["column 'x'", "not finite"] },
    Case { what: "inf", reader: Reader::Contacts, text: "contact,grain_a,grain_b,x,y,z\n1,1,2,inf,0,0\n", line: Some(2), needles: &["column 'x'", "not finite"] },
    Case { what: "non-integer id", reader: Reader::Grains, text: "grain,x,y,z,volume\n1.5,0,0,0,1\n", line: Some(2), needles: &["column 'grain'", "not an integer id"] },
    Case { what: "duplicate grain id", reader: Reader::IncrementGrains, text: "grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n1,0,1,0,2\n3,0,1,0,2\n", line: Some(4), needles: &["column 'grain'", "grain 1 appears twice", "first on line 2"] },
    Case { what: "duplicate contact id", reader: Reader::IncrementContacts, text: "contact,grain_a,grain_b,x,y,z\n1,1,2,0.5,0,0\n1,1,3,0,0.5,0\n", line: Some(3), needles: &["column 'contact'", "contact 1 appears twice"] },
    Case { what: "contact names a grain that does not exist", reader: Reader::IncrementContacts, text: "contact,grain_a,grain_b,x,y,z\n1,1,7,0.5,0,0\n", line: Some(2), needles: &["column 'grain_b'", "grain 7", "not in the grains table", "valid_grains.csv"] },
    Case { what: "contact names a grain_a that does not exist", reader: Reader::IncrementContacts, text: "contact,grain_a,grain_b,x,y,z\n1,9,2,0.5,0,0\n", line: Some(2), needles: &["column 'grain_a'", "grain 9"] },
    Case { what: "contact of a grain with itself", reader: Reader::IncrementContacts, text: "contact,grain_a,grain_b,x,y,z\n1,2,2,0.5,0,0\n", line: Some(2), needles: &["column 'grain_b'", "joins grain 2 with itself"] },
    Case { what: "zero volume", reader: Reader::IncrementGrains, text: "grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,0\n3,0,1,0,1\n", line: Some(3), needles: &["column 'volume'", "grain 2 has volume 0"] },
    Case { what: "negative volume", reader: Reader::IncrementGrains, text: "grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n3,0,1,0,-2\n", line: Some(4), needles: &["column 'volume'", "grain 3 has volume -2"] },
    Case { what: "non-unit normal", reader: Reader::IncrementContacts, text: "contact,grain_a,grain_b,x,y,z,nx,ny,nz\n1,1,2,0.5,0,0,2,0,0\n", line: Some(2), needles: &["column 'nx'", "contact 1 has a normal of length 2"] },
    Case { what: "zero normal", reader: Reader::IncrementContacts, text: "contact,grain_a,grain_b,x,y,z,nx,ny,nz\n1,1,2,0.5,0,0,0,0,0\n", line: Some(2), needles: &["column 'nx'", "normal of length 0"] },
    Case { what: "partly empty normal", reader: Reader::Contacts, text: "contact,grain_a,grain_b,x,y,z,nx,ny,nz\n1,1,2,0.5,0,0,1,,\n", line: Some(2), needles: &["column 'nx'", "partly empty normal"] },
    Case { what: "boundary used by a contact but not declared", reader: Reader::IncrementContacts, text: "contact,grain_a,grain_b,x,y,z\n1,1,floor,0.5,0,0\n", line: Some(2), needles: &["column 'grain_b'", "boundary 'floor' which is not declared", "declared: top"] },
    Case { what: "stress for a grain that does not exist", reader: Reader::Stress, text: "grain,sxx,syy,szz,syz,sxz,sxy\n8,0,0,0,0,0,0\n", line: Some(2), needles: &["column 'grain'", "grain 8 is not in the grains table"] },
    Case { what: "duplicate stress row", reader: Reader::Stress, text: "grain,sxx,syy,szz,syz,sxz,sxy\n1,0,0,0,0,0,0\n1,0,0,0,0,0,0\n", line: Some(3), needles: &["column 'grain'", "grain 1 has a second stress row"] },
    Case { what: "negative std", reader: Reader::Stress, text: "grain,sxx,syy,szz,syz,sxz,sxy,std\n1,0,0,0,0,0,0,-1\n", line: Some(2), needles: &["column 'std'", "must be positive"] },
    Case { what: "unknown key in boundaries.toml", reader: Reader::Boundaries, text: "[[boundary]]\nname = \"top\"\nnormal = [0, 0, 1]\nsmoth = true\n", line: Some(4), needles: &["smoth"] },
    Case { what: "boundary with 2 components in 3D", reader: Reader::Boundaries, text: "[[boundary]]\nname = \"top\"\nnormal = [0, 1]\n", line: Some(3), needles: &["column 'normal'", "boundary 'top'", "expected 3"] },
    Case { what: "HEXRD: missing columns", reader: Reader::Hexrd, text: "# header\n0 1.0 0.0 0 0 0\n", line: Some(2), needles: &["6 numbers where a HEXRD grains.out row has 21"] },
    Case { what: "HEXRD: non-numeric", reader: Reader::Hexrd, text: "0 1.0 x 0 0 0 0 0 0 1 1 1 0 0 0 0 0 0 0 0 0\n", line: Some(1), needles: &["column 'chi^2'", "'x' is not a number"] },
    Case { what: "HEXRD: NaN", reader: Reader::Hexrd, text: "0 1.0 0 0 0 0 nan 0 0 1 1 1 0 0 0 0 0 0 0 0 0\n", line: Some(1), needles: &["column 't_vec_c[0]'", "not finite"] },
    Case { what: "HEXRD: duplicate grain id", reader: Reader::Hexrd, text: "0 1.0 0 0 0 0 0 0 0 1 1 1 0 0 0 0 0 0 0 0 0\n0 1.0 0 0 0 0 0 0 0 1 1 1 0 0 0 0 0 0 0 0 0\n", line: Some(2), needles: &["column 'grain ID'", "grain 0 appears twice"] },
    Case { what: "HEXRD: shifted columns", reader: Reader::Hexrd, text: "0 1.0 0 0 0 0 0 0 0 1 1 1 0 0 0 0.1 0 0 0 0 0\n", line: Some(1), needles: &["grain 0", "disagree"] },
    Case { what: "ImageD11: truncated UBI", reader: Reader::Imaged11, text: "#UBI:\n5.77 0 0\n0 5.77 0\n", line: Some(3), needles: &["ends inside the UBI matrix started on line 2"] },
    Case { what: "ImageD11: UBI row with 2 numbers", reader: Reader::Imaged11, text: "#UBI:\n5.77 0 0\n0 5.77\n0 0 5.77\n", line: Some(3), needles: &["a UBI row has 3 numbers, found 2"] },
    Case { what: "ImageD11: non-numeric", reader: Reader::Imaged11, text: "#UBI:\n5.77 0 0\n0 q 0\n0 0 5.77\n", line: Some(3), needles: &["column 'UBI[1,1]'", "'q' is not a number"] },
    Case { what: "ImageD11: singular UBI", reader: Reader::Imaged11, text: "#UBI:\n5.77 0 0\n5.77 0 0\n0 0 5.77\n", line: Some(2), needles: &["column 'UBI'", "grain 0", "singular"] },
    Case { what: "ImageD11: translation with 2 numbers", reader: Reader::Imaged11, text: "#translation: 1 2\n#UBI:\n5.77 0 0\n0 5.77 0\n0 0 5.77\n", line: Some(1), needles: &["column 'translation'", "needs 3 numbers, found 2"] },
    Case { what: "MIDAS: missing header", reader: Reader::Midas, text: "1\t1\t0\n", line: Some(1), needles: &["missing header"] },
    Case { what: "MIDAS: missing columns", reader: Reader::Midas, text: "%GrainID\tO11\tX\n1\t1\t0\n", line: Some(1), needles: &["missing columns", "O12", "eKen11"] },
    Case { what: "strain table: non-numeric", reader: Reader::StrainTable, text: "grain,exx,eyy,ezz,eyz,exz,exy\n1,0,0,zero,0,0,0\n", line: Some(2), needles: &["column 'ezz'", "'zero' is not a number"] },
    Case { what: "strain table: duplicate grain", reader: Reader::StrainTable, text: "grain,exx,eyy,ezz,eyz,exz,exy\n4,0,0,0,0,0,0\n4,0,0,0,0,0,0\n", line: Some(3), needles: &["column 'grain'", "grain 4 appears twice"] },
    Case { what: "material: unknown stress unit", reader: Reader::Material, text: "model = \"isotropic\"\nyoungs_modulus = 70\npoisson_ratio = 0.25\nstress_unit = \"psi\"\n", line: Some(4), needles: &["column 'stress_unit'", "unknown stress unit 'psi'"] },
    Case { what: "material: missing stress unit", reader: Reader::Material, text: "model = \"isotropic\"\nyoungs_modulus = 70\npoisson_ratio = 0.25\n", line: None, needles: &["column 'stress_unit'", "stress_unit is required"] },
    Case { what: "material: unknown key", reader: Reader::Material, text: "model = \"isotropic\"\nyoungs_modulus = 70\npoisons_ratio = 0.25\n", line: Some(3), needles: &["poisons_ratio"] },
    Case { what: "material: bad Poisson ratio", reader: Reader::Material, text: "model = \"isotropic\"\nyoungs_modulus = 70\npoisson_ratio = 0.7\nstress_unit = \"GPa\"\n", line: Some(3), needles: &["column 'poisson_ratio'", "0.7"] },
    Case { what: "material: reference cell of 5 numbers", reader: Reader::Material, text: "preset = \"quartz\"\nreference_cell = [1, 2, 3, 4, 5]\n", line: Some(2), needles: &["column 'reference_cell'", "found 5"] },
    // ---- PLACEHOLDER (readers written in parallel by others; add their cases here) ----------
    // manifest (`campaign.toml`): units missing or unknown (`length_unit = "furlong"`), a 2D
    //   campaign given 3D tensors, an increment whose files are missing, a boundary declared
    //   twice — each with the manifest's path and the key's line.
    // labelled-volume TIFF / HDF5: wrong dtype, wrong rank, missing dataset path — with the
    //   dataset path in `column`.
    // netCDF parts for merge: in `tests/merge_parts.rs` (not netCDF, a missing variable, a
    //   damaged value inside an increment's slice; the binary's exit codes 2 and 1).
    // -------------------------------------------------------------------------------------------
];

#[test]
fn malformed_inputs_are_located() {
    let dir = tempfile::tempdir().unwrap();
    let mut failures = Vec::new();
    for c in CASES {
        let e = match c.reader.run(dir.path(), c.text.as_bytes()) {
            Ok(()) => {
                failures.push(format!("{}: accepted", c.what));
                continue;
            }
            Err(e) => e,
        };
        let msg = e.to_string();
        let path = dir.path().join(c.reader.file_name());
        // The message starts with the file (the form editors link to), then the line.
        let prefix = match c.line {
            Some(l) => format!("{}:{l}: ", path.display()),
            None => format!("{}: ", path.display()),
        };
        if !msg.starts_with(&prefix) || e.line != c.line {
            failures.push(format!("{}: expected to start with '{prefix}' (line {:?}), got '{msg}'", c.what, c.line));
        }
        for n in c.needles {
            if !msg.contains(n) {
                failures.push(format!("{}: '{msg}' lacks '{n}'", c.what));
            }
        }
        if c.line.is_none() && e.column.is_none() {
            failures.push(format!("{}: neither line nor column in '{msg}'", c.what));
        }
    }
    assert!(failures.is_empty(), "{} of {} cases fail:\n{}", failures.len(), CASES.len(), failures.join("\n"));
}

/// The cases whose inputs are not one file of [`CASES`].
#[test]
fn malformed_inputs_across_files_are_located() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    let si = InputUnits::default();
    let w = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let g = w("grains.csv", GRAINS);
    let c = w("contacts.csv", CONTACTS);

    // An increment whose stress file is missing: the message names it.
    let missing = dir.join("increment_07").join("stress.csv");
    let e = read_increment(&g, &c, Some(&missing), boundaries(), Path::new("b.toml"), Dim::Three, &si).unwrap_err();
    assert!(e.to_string().starts_with(&format!("{}: cannot read", missing.display())), "{e}");
    // … and its grains file.
    let e = read_increment(&missing.with_file_name("grains.csv"), &c, None, boundaries(), Path::new("b.toml"), Dim::Three, &si).unwrap_err();
    assert!(e.to_string().contains("increment_07") && e.to_string().contains("grains.csv"), "{e}");

    // A 2D campaign given 3D tensors: the stress table of a 2D fabric with szz.
    let g2 = w("grains2d.csv", "grain,x,y,volume\n1,0,0,1\n2,1,0,1\n");
    let c2 = w("contacts2d.csv", "contact,grain_a,grain_b,x,y\n1,1,2,0.5,0\n");
    let s3 = w("stress3d.csv", "# measured\ngrain,sxx,syy,szz,syz,sxz,sxy\n1,0,0,0,0,0,0\n");
    let e = read_increment(&g2, &c2, Some(&s3), vec![], Path::new("b.toml"), Dim::Two, &si).unwrap_err();
    let msg = e.to_string();
    assert!(msg.starts_with(&format!("{}:2: column 'szz'", s3.display())), "{msg}");
    assert!(msg.contains("3D table but the campaign is 2D"), "{msg}");
    // … and 3D grains.
    let e = read_grains(&g, Dim::Two, &si).unwrap_err();
    assert!(e.to_string().starts_with(&format!("{}:2: column 'z'", g.display())) && e.to_string().contains("campaign is 2D"), "{e}");

    // A boundary with a non-unit normal: the boundaries file and the boundary's name.
    let b = w("bad_boundaries.toml", "[[boundary]]\nname = \"top\"\nnormal = [0, 2, 0]\n");
    let bounds = read_boundaries(&b, Dim::Three, &si).unwrap();
    let e = read_increment(&g, &c, None, bounds, &b, Dim::Three, &si).unwrap_err();
    assert!(e.to_string().contains("bad_boundaries.toml") && e.to_string().contains("boundary 'top'") && e.to_string().contains("length 2"), "{e}");

    // ImageD11 translations without a declared length unit: the line of the translation.
    let m = w("units.map", "#translation: 1 2 3\n#UBI:\n5.77 0 0\n0 5.77 0\n0 0 5.77\n");
    let opts = ReadOptions { length_unit: None, ..strain_options() };
    let e = read_imaged11_map(&m, &opts).unwrap_err();
    assert!(e.to_string().starts_with(&format!("{}:1: column 'translation'", m.display())), "{e}");
    assert!(e.to_string().contains("declare the length unit"), "{e}");

    // A strain table with positions but no declared unit.
    let t = w("strain_pos.csv", STRAIN_TABLE);
    let e = read_strain(&t, StrainFormat::Table, &ReadOptions { length_unit: None, ..ReadOptions::default() }).unwrap_err();
    assert!(e.to_string().contains("strain_pos.csv") && e.to_string().contains("declare their length unit"), "{e}");

    // MIDAS: an orientation that is not a rotation, on its line and column.
    let mut midas = String::from_utf8(fixture("midas/GrainsSim.csv")).unwrap();
    let (hdr_end, first) = {
        let lines: Vec<&str> = midas.lines().collect();
        let k = lines.iter().position(|l| !l.starts_with('%')).unwrap();
        (k, lines[k].to_string())
    };
    let mut f: Vec<String> = first.split('\t').map(String::from).collect();
    f[1] = "2.0".into(); // O11
    midas = midas.replacen(&first, &f.join("\t"), 1);
    let mp = w("Grains.csv", &midas);
    let e = read_midas(&mp, &strain_options()).unwrap_err();
    assert!(e.to_string().starts_with(&format!("{}:{}: column 'O11'", mp.display(), hdr_end + 1)), "{e}");
    assert!(e.to_string().contains("not a rotation"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// (b) Property tests: random bytes and mutations of valid files never panic
// ---------------------------------------------------------------------------------------------

/// One way to damage a file.
#[derive(Debug, Clone)]
enum Mutation {
    /// XOR the byte at (position mod len) with a non-zero mask.
    FlipByte(usize, u8),
    /// Insert a byte.
    InsertByte(usize, u8),
    DeleteLine(usize),
    DuplicateLine(usize),
    /// Swap two fields (split at ',', tab or spaces) of a line.
    SwapFields(usize, usize, usize),
    /// Cut the file at (position mod len).
    Truncate(usize),
    /// Replace the n-th number-looking field with a hostile value.
    ReplaceNumber(usize, &'static str),
    /// Prepend a UTF-8 byte-order mark.
    Bom,
    /// Turn every `\n` into `\r\n`.
    Crlf,
    /// Make a line very long (a number of 10⁵ digits, or many fields).
    LongLine(usize, bool),
    /// Empty a whole field.
    EmptyField(usize, usize),
}

const HOSTILE: &[&str] = &[
    "NaN", "nan", "inf", "-inf", "1e308", "-1e308", "1e309", "-0", "0", "9223372036854775807", "9223372036854775808",
    "-9223372036854775809", "99999999999999999999999", "", "1e-320", "0x10", "1,5", "\"", "#", "\u{00e9}", "+", "-", "e5",
];

fn mutation() -> impl Strategy<Value = Mutation> {
    let n = any::<usize>();
    prop_oneof![
        (n.clone(), 1u8..=255).prop_map(|(p, m)| Mutation::FlipByte(p, m)),
        (n.clone(), any::<u8>()).prop_map(|(p, b)| Mutation::InsertByte(p, b)),
        n.clone().prop_map(Mutation::DeleteLine),
        n.clone().prop_map(Mutation::DuplicateLine),
        (n.clone(), n.clone(), n.clone()).prop_map(|(l, a, b)| Mutation::SwapFields(l, a, b)),
        n.clone().prop_map(Mutation::Truncate),
        (n.clone(), proptest::sample::select(HOSTILE)).prop_map(|(k, v)| Mutation::ReplaceNumber(k, v)),
        Just(Mutation::Bom),
        Just(Mutation::Crlf),
        (n.clone(), any::<bool>()).prop_map(|(l, d)| Mutation::LongLine(l, d)),
        (n.clone(), n).prop_map(|(l, f)| Mutation::EmptyField(l, f)),
    ]
}

fn split_lines(data: &[u8]) -> Vec<Vec<u8>> {
    data.split(|&b| b == b'\n').map(<[u8]>::to_vec).collect()
}

fn join_lines(lines: &[Vec<u8>]) -> Vec<u8> {
    lines.join(&b'\n')
}

fn is_sep(b: u8) -> bool {
    matches!(b, b',' | b'\t' | b' ')
}

/// (start, end) of the fields of `line`.
fn fields(line: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = 0;
    for (i, &b) in line.iter().enumerate() {
        if is_sep(b) {
            if i > start {
                out.push((start, i));
            }
            start = i + 1;
        }
    }
    if line.len() > start {
        out.push((start, line.len()));
    }
    out
}

fn apply(data: &[u8], m: &Mutation) -> Vec<u8> {
    let mut d = data.to_vec();
    let len = d.len().max(1);
    match *m {
        Mutation::FlipByte(p, mask) => {
            if !d.is_empty() {
                d[p % len] ^= mask;
            }
        }
        Mutation::InsertByte(p, b) => d.insert(p % (d.len() + 1), b),
        Mutation::Truncate(p) => d.truncate(p % len),
        Mutation::Bom => {
            d.splice(0..0, [0xEF, 0xBB, 0xBF]);
        }
        Mutation::Crlf => {
            d = String::from_utf8_lossy(&d).replace('\n', "\r\n").into_bytes();
        }
        Mutation::DeleteLine(l) | Mutation::DuplicateLine(l) | Mutation::SwapFields(l, ..) | Mutation::LongLine(l, _) | Mutation::EmptyField(l, _) => {
            let mut lines = split_lines(&d);
            let k = l % lines.len();
            match *m {
                Mutation::DeleteLine(_) => {
                    lines.remove(k);
                }
                Mutation::DuplicateLine(_) => {
                    let x = lines[k].clone();
                    lines.insert(k, x);
                }
                Mutation::SwapFields(_, a, b) => {
                    let f = fields(&lines[k]);
                    if f.len() >= 2 {
                        let (a, b) = (a % f.len(), b % f.len());
                        let (a, b) = (a.min(b), a.max(b));
                        if a != b {
                            let line = &lines[k];
                            let mut out = line[..f[a].0].to_vec();
                            out.extend_from_slice(&line[f[b].0..f[b].1]);
                            out.extend_from_slice(&line[f[a].1..f[b].0]);
                            out.extend_from_slice(&line[f[a].0..f[a].1]);
                            out.extend_from_slice(&line[f[b].1..]);
                            lines[k] = out;
                        }
                    }
                }
                Mutation::LongLine(_, digits) => {
                    if digits {
                        lines[k].extend(std::iter::repeat_n(b'9', 100_000));
                    } else {
                        for _ in 0..5_000 {
                            lines[k].extend_from_slice(b",1");
                        }
                    }
                }
                Mutation::EmptyField(_, fi) => {
                    let f = fields(&lines[k]);
                    if !f.is_empty() {
                        let (s, e) = f[fi % f.len()];
                        lines[k].drain(s..e);
                    }
                }
                _ => unreachable!(),
            }
            d = join_lines(&lines);
        }
        Mutation::ReplaceNumber(k, v) => {
            // The k-th field (over the whole file) that parses as a number.
            let mut lines = split_lines(&d);
            let nums: Vec<(usize, usize, usize)> = lines
                .iter()
                .enumerate()
                .flat_map(|(li, line)| {
                    fields(line)
                        .into_iter()
                        .filter(|&(s, e)| std::str::from_utf8(&line[s..e]).is_ok_and(|t| t.parse::<f64>().is_ok()))
                        .map(move |(s, e)| (li, s, e))
                        .collect::<Vec<_>>()
                })
                .collect();
            if !nums.is_empty() {
                let (li, s, e) = nums[k % nums.len()];
                lines[li].splice(s..e, v.bytes());
                d = join_lines(&lines);
            }
        }
    }
    d
}

fn cases(default: u32) -> ProptestConfig {
    let n = std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default);
    ProptestConfig { cases: n, failure_persistence: None, ..ProptestConfig::default() }
}

fn reader() -> impl Strategy<Value = Reader> {
    proptest::sample::select(&ALL_READERS[..])
}

/// Bytes that look a little like the text files: digits, separators, newlines, `#`/`%`, letters.
fn texty_bytes() -> impl Strategy<Value = Vec<u8>> {
    proptest::collection::vec(
        prop_oneof![
            4 => proptest::sample::select(&b"0123456789.-+eE,\t \n#%[]=\"abcnxyzUBI:"[..]),
            1 => any::<u8>(),
        ],
        0..400,
    )
}

proptest! {
    #![proptest_config(cases(96))]

    #[test]
    fn prop_random_bytes_never_panic(r in reader(), data in proptest::collection::vec(any::<u8>(), 0..600)) {
        let dir = tempfile::tempdir().unwrap();
        check_no_panic(r, dir.path(), &data)?;
    }

    #[test]
    fn prop_text_like_bytes_never_panic(r in reader(), data in texty_bytes()) {
        let dir = tempfile::tempdir().unwrap();
        check_no_panic(r, dir.path(), &data)?;
    }
}

proptest! {
    #![proptest_config(cases(160))]

    #[test]
    fn prop_mutated_valid_files_never_panic(r in reader(), ms in proptest::collection::vec(mutation(), 1..5)) {
        let dir = tempfile::tempdir().unwrap();
        let mut data = r.valid();
        for m in &ms {
            data = apply(&data, m);
        }
        check_no_panic(r, dir.path(), &data)?;
    }
}

proptest! {
    #![proptest_config(cases(48))]

    /// The other real fixtures (HEXRD α-Zr with large strains, the 101-grain ImageD11 map) and
    /// the crystal material, mutated.
    #[test]
    fn prop_mutated_fixtures_never_panic(
        which in 0usize..4,
        ms in proptest::collection::vec(mutation(), 1..4),
    ) {
        let dir = tempfile::tempdir().unwrap();
        let (r, seed): (Reader, Vec<u8>) = match which {
            0 => (Reader::Hexrd, fixture("hexrd/alpha-zr-state0000.grains.out")),
            1 => (Reader::Hexrd, fixture("hexrd/ruby-single-scan0.grains.out")),
            2 => (Reader::Imaged11, fixture("imaged11/CuAlBe_scan10.map")),
            _ => (Reader::Material, MATERIAL_CRYSTAL.into()),
        };
        let mut data = seed;
        for m in &ms {
            data = apply(&data, m);
        }
        check_no_panic(r, dir.path(), &data)?;
    }
}

/// The seeds themselves are valid: otherwise the mutations would only test the first error.
#[test]
fn seeds_are_valid() {
    let dir = tempfile::tempdir().unwrap();
    for r in ALL_READERS {
        r.run(dir.path(), &r.valid()).unwrap_or_else(|e| panic!("{r:?}: {e}"));
    }
    Reader::Hexrd.run(dir.path(), &fixture("hexrd/alpha-zr-state0000.grains.out")).unwrap();
    Reader::Imaged11.run(dir.path(), &fixture("imaged11/CuAlBe_scan10.map")).unwrap();
    Reader::Material.run(dir.path(), MATERIAL_CRYSTAL.as_bytes()).unwrap();
}

/// Every kind of mutation changes its input (a mutation that is a no-op tests nothing).
#[test]
fn mutations_change_the_input() {
    let seed = GRAINS.as_bytes();
    let ms = [
        Mutation::FlipByte(3, 1),
        Mutation::InsertByte(3, b'x'),
        Mutation::DeleteLine(2),
        Mutation::DuplicateLine(2),
        Mutation::SwapFields(3, 0, 4),
        Mutation::Truncate(20),
        Mutation::ReplaceNumber(0, "NaN"),
        Mutation::Bom,
        Mutation::Crlf,
        Mutation::LongLine(1, true),
        Mutation::EmptyField(2, 1),
    ];
    for m in &ms {
        assert_ne!(apply(seed, m), seed, "{m:?}");
    }
    assert_eq!(apply(b"a,b,c", &Mutation::SwapFields(0, 0, 2)), b"c,b,a");
    assert_eq!(apply(b"1,x,2.5", &Mutation::ReplaceNumber(1, "inf")), b"1,x,inf");
}

// ---------------------------------------------------------------------------------------------
// Regression inputs: panics found by fuzzing, named after what broke
// ---------------------------------------------------------------------------------------------

// Found by hand-fuzzing the binary with the hostile numbers of [`HOSTILE`]: values finite in
// the file but near f64::MAX made the normal matrix infinite, and `grainforce solve` panicked
// in `solve::analyse` ("a positive shift makes the normal matrix definite") with exit 101.
// Fixed at the input edge (fabric::MAX_COORDINATE, tables::STD_RANGE, overflow on conversion).

fn regression(k: usize, text: &str, needle: &str) {
    let d = tempfile::tempdir().unwrap();
    let mut files: [Option<&[u8]>; 4] = [None; 4];
    files[k] = Some(text.as_bytes());
    for method in ["lsq", "equilibrium", "conic"] {
        let (code, err) = solve_with(d.path(), files, &["--method", method, "--stress-unit", "MPa"]);
        assert_eq!(code, Some(2), "--method {method}: {err}");
        assert!(err.contains(needle), "--method {method}: stderr lacks '{needle}': {err}");
    }
}

#[test]
fn regression_solve_panicked_on_a_centroid_of_1e308() {
    regression(0, "grain,x,y,z,volume\n1,0,0,0,1\n2,1e308,0,0,1\n", "grains.csv:3: column 'x': grain 2 has a centroid coordinate of 1e308 m");
}

#[test]
fn regression_solve_panicked_on_a_contact_point_of_1e308() {
    let c = "contact,grain_a,grain_b,x,y,z,nx,ny,nz\n1,1,2,0.5,0,0,1,0,0\n2,1,top,-0.5,0,0,-1,0,0\n3,2,top,1e308,0,0,1,0,0\n";
    regression(1, c, "contacts.csv:4: column 'x': contact 3 has a point coordinate of 1e308 m");
}

#[test]
fn regression_solve_panicked_on_stds_1e308_apart() {
    let s = "grain,sxx,syy,szz,syz,sxz,sxy,std\n1,-1,0,0,0,0,0,1e302\n2,-1,0,0,0,0,0,1\n";
    regression(2, s, "stress.csv:2: column 'std': standard deviation 1e308 Pa is outside");
}

#[test]
fn regression_stress_in_mpa_overflowing_pa_was_accepted_as_infinite() {
    let s = "grain,sxx,syy,szz,syz,sxz,sxy\n1,-1,0,0,0,0,0\n2,-1,0,0,0,1e308,0\n";
    regression(2, s, "stress.csv:3: column 'sxz': '1e308' overflows when converted to Pa");
}

// ---------------------------------------------------------------------------------------------
// The binary
// ---------------------------------------------------------------------------------------------

const BIN_GRAINS: &str = "grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n";
const BIN_CONTACTS: &str = "contact,grain_a,grain_b,x,y,z,nx,ny,nz\n1,1,2,0.5,0,0,1,0,0\n2,1,top,-0.5,0,0,-1,0,0\n3,2,top,1.5,0,0,1,0,0\n";
const BIN_STRESS: &str = "grain,sxx,syy,szz,syz,sxz,sxy\n1,-1,0,0,0,0,0\n2,-1,0,0,0,0,0\n";
const BIN_BOUNDARIES: &str = "[[boundary]]\nname = \"top\"\nnormal = [1, 0, 0]\nsmooth = true\n";

/// Runs `grainforce solve` on the four files (each `None` = the valid one) and returns
/// (exit code, stderr).
fn solve_with(dir: &Path, files: [Option<&[u8]>; 4], extra: &[&str]) -> (Option<i32>, String) {
    let names = ["grains.csv", "contacts.csv", "stress.csv", "boundaries.toml"];
    let valid = [BIN_GRAINS, BIN_CONTACTS, BIN_STRESS, BIN_BOUNDARIES];
    for k in 0..4 {
        std::fs::write(dir.join(names[k]), files[k].unwrap_or(valid[k].as_bytes())).unwrap();
    }
    let out = Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .current_dir(dir)
        .args(["solve", "--grains", names[0], "--contacts", names[1], "--stress", names[2], "--boundaries", names[3], "-o", "forces.csv", "-q"])
        .args(extra)
        .output()
        .unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn binary_rejects_malformed_inputs_with_exit_2() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    // The valid set runs (so that the failures below are the inputs' doing).
    let (code, err) = solve_with(dir, [None; 4], &[]);
    assert!(code == Some(0) || code == Some(1), "valid inputs: exit {code:?}: {err}");

    let cases: [(usize, &[u8], &str); 8] = [
        (0, b"grain,x,y,z,volume\n1,0,0,0,1\n2,NaN,0,0,1\n", "grains.csv:3: column 'x'"),
        (0, b"grain,x,y,z,volume\n1,0,0,0,1\n1,1,0,0,1\n", "grains.csv:3: column 'grain'"),
        (1, b"contact,grain_a,grain_b,x,y,z\n1,1,2,0.5,0,0\n2,1,floor,0,0,0\n", "contacts.csv:3: column 'grain_b'"),
        (1, b"contact,grain_a,grain_b,x,y,z\n1,1,1,0.5,0,0\n", "contacts.csv:2: column 'grain_b'"),
        (2, b"grain,sxx,syy,szz,syz,sxz\n1,0,0,0,0,0\n", "stress.csv:1: missing column sxy"),
        (2, b"grain,sxx,syy,szz,syz,sxz,sxy\n1,0,0,0,0,0,1e309\n", "stress.csv:2: column 'sxy'"),
        (3, b"[[boundary]]\nname = \"top\"\nnormal = [1, 0, 0]\nsmooth = maybe\n", "boundaries.toml:4"),
        (3, &[0xff, 0xfe, 0x00, 0x5b], "boundaries.toml"),
    ];
    for (k, text, needle) in cases {
        let mut files: [Option<&[u8]>; 4] = [None; 4];
        files[k] = Some(text);
        let (code, err) = solve_with(dir, files, &[]);
        assert_eq!(code, Some(2), "{needle}: {err}");
        assert!(err.contains(needle), "stderr lacks '{needle}': {err}");
    }
    // Unknown unit on the command line.
    let (code, err) = solve_with(dir, [None; 4], &["--length-unit", "furlong"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("unknown length unit 'furlong'"), "{err}");
    // A missing file.
    solve_with(dir, [None; 4], &[]); // restore the valid files
    let out = Command::new(env!("CARGO_BIN_EXE_grainforce"))
        .current_dir(dir)
        .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "nowhere/stress.csv", "--boundaries", "boundaries.toml", "-o", "f.csv"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nowhere/stress.csv: cannot read"), "{err}");
}

/// Random mutations of each input file: the binary never panics (101) or dies on a signal, and
/// an input error (exit 2) names the file.
#[test]
fn binary_never_panics_on_mutated_inputs() {
    let n: usize = std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).map(|c: usize| (c / 8).max(24)).unwrap_or(24);
    let d = tempfile::tempdir().unwrap();
    let mut runner = proptest::test_runner::TestRunner::new(cases(n as u32));
    let strat = (0usize..4, proptest::collection::vec(mutation(), 1..4));
    runner
        .run(&strat, |(k, ms)| {
            let names = ["grains.csv", "contacts.csv", "stress.csv", "boundaries.toml"];
            let mut data = [BIN_GRAINS, BIN_CONTACTS, BIN_STRESS, BIN_BOUNDARIES][k].as_bytes().to_vec();
            for m in &ms {
                data = apply(&data, m);
            }
            let mut files: [Option<&[u8]>; 4] = [None; 4];
            files[k] = Some(&data);
            let (code, err) = solve_with(d.path(), files, &[]);
            prop_assert!(matches!(code, Some(0..=2)), "exit {code:?} on {:?}: {err}", String::from_utf8_lossy(&data));
            if code == Some(2) {
                // The damaged file, or the file it made inconsistent (a contact naming a grain
                // that the damaged grains table lost is reported in contacts.csv).
                prop_assert!(names.iter().any(|n| err.contains(n)), "exit 2 without naming a file: {err}");
            }
            Ok(())
        })
        .unwrap();
}
