//! Robustness of the streaming merge (issue 7, "netCDF parts for merge"): a part that is not a
//! results file, a part missing a variable, a part whose values are damaged inside an increment's
//! slice — every error names the file (and the variable), `grainforce merge` exits 2 for parts
//! that cannot be merged and 1 when the write fails, and no output file (nor temporary) is left.
//!
//! One test function: the in-process checks close every file before the binary is spawned (HDF5's
//! file locks are inherited by forked children).

use std::path::{Path, PathBuf};
use std::process::Command;

use grainforce::output::netcdf::{
    read_results, write_results, ContactKey, ContactRecordOut, GrainRecord, IncrementRecord, MergePlan, ResultsFile, ResultsMeta, FORMAT,
};
use grainforce::tensor::Vec3;

/// Increments `ids` over grains 1..=3 and contacts 1-2, 2-3, 3-top.
fn part(ids: &[i64], history: &str) -> ResultsFile {
    let incs = ids
        .iter()
        .map(|&k| {
            let mut inc = IncrementRecord::new(k);
            inc.n_grains = 3;
            inc.n_contacts = 3;
            for g in 1..=3 {
                inc.grains.push(GrainRecord::new(g, Vec3::new(g as f64, k as f64, 0.0), 1e-9));
            }
            for (key, x) in [(ContactKey::grains(1, 2), 1.5), (ContactKey::grains(2, 3), 2.5), (ContactKey::boundary(3, "top"), 3.5)] {
                let f = Vec3::new(x, -(k as f64), 0.25);
                inc.contacts.push(ContactRecordOut::new(key, Vec3::new(x, 0.0, 0.0), Some(Vec3::x()), Some(f), None));
            }
            inc
        })
        .collect();
    ResultsFile::from_increments(ResultsMeta::new("t", "robustness", history), 3, incs).unwrap()
}

fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir).unwrap().filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| n.ends_with(".tmp")).collect()
}

fn merge_binary(parts: &[&PathBuf], out: &Path) -> (Option<i32>, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_grainforce")).arg("merge").args(parts).arg("-o").arg(out).arg("--quiet").output().unwrap();
    (o.status.code(), String::from_utf8_lossy(&o.stderr).into_owned())
}

#[test]
fn damaged_parts_are_named_and_leave_no_output() {
    let d = tempfile::tempdir().unwrap();
    let p = |n: &str| d.path().join(n);
    let (good1, good2) = (p("part1.nc"), p("part2.nc"));
    write_results(&good1, &part(&[0, 2], "part 1")).unwrap();
    write_results(&good2, &part(&[1, 3], "part 2")).unwrap();
    let out = p("merged.nc");

    // Sanity: the good parts merge (in process) into what one file of all increments holds.
    MergePlan::new(&[good1.clone(), good2.clone()]).unwrap().write(&out).unwrap();
    let merged = read_results(&out).unwrap();
    assert!(merged.same_data(&part(&[0, 1, 2, 3], "")));
    std::fs::remove_file(&out).unwrap();

    // Not netCDF at all.
    let text = p("notes.nc");
    std::fs::write(&text, "not a results file\n").unwrap();
    let e = MergePlan::new(&[good1.clone(), text.clone()]).unwrap_err().to_string();
    assert!(e.contains("notes.nc") && e.contains("cannot open as netCDF"), "{e}");

    // A results file missing a variable.
    let missing = p("missing.nc");
    {
        let mut f = ::netcdf::create_with(&missing, ::netcdf::Options::NETCDF4).unwrap();
        f.add_attribute("grainforce_format", FORMAT).unwrap();
        f.add_attribute("spatial_dimension", 3i32).unwrap();
        for (name, n) in [("component", 3), ("row", 3), ("col", 3), ("grain", 3), ("contact", 3)] {
            f.add_dimension(name, n).unwrap();
        }
        f.add_unlimited_dimension("increment").unwrap();
        f.add_variable::<i32>("status", &["increment"]).unwrap();
    }
    let e = MergePlan::new(&[good1.clone(), missing.clone()]).unwrap_err().to_string();
    assert!(e.contains("missing.nc") && e.contains("variable 'grain_flagged': missing"), "{e}");

    // A value inside increment 3's slice (position 1 of part 2) damaged: the plan (ids and keys)
    // is fine; the streamed write fails on that slice, naming the file and the variable.
    let damaged = p("damaged.nc");
    std::fs::copy(&good2, &damaged).unwrap();
    {
        let mut f = ::netcdf::append(&damaged).unwrap();
        let mut v = f.variable_mut("grain_present").unwrap();
        v.put_values(&[7i8], [1..2, 2..3]).unwrap();
    }
    let plan = MergePlan::new(&[good1.clone(), damaged.clone()]).unwrap();
    assert_eq!(plan.increment_ids(), vec![0, 1, 2, 3]);
    let e = plan.write(&out).unwrap_err().to_string();
    assert!(e.contains("damaged.nc") && e.contains("grain_present") && e.contains("value 7"), "{e}");
    assert!(!out.exists());
    assert!(leftovers(d.path()).is_empty(), "{:?}", leftovers(d.path()));

    // The binary: exit 2 for parts that cannot be merged or read (a part found damaged only
    // when its increments are read too: it is bad input, not a failed write); no output.
    for (bad, code, needle) in [(&text, 2, "notes.nc"), (&missing, 2, "grain_flagged"), (&damaged, 2, "grain_present")] {
        let (c, stderr) = merge_binary(&[&good1, bad], &out);
        assert_eq!(c, Some(code), "{}: {stderr}", bad.display());
        assert!(stderr.contains(needle), "{stderr}");
        assert!(!out.exists(), "{}", bad.display());
    }
    assert!(leftovers(d.path()).is_empty(), "{:?}", leftovers(d.path()));
    let (c, stderr) = merge_binary(&[&good1, &good2], &out);
    assert_eq!(c, Some(0), "{stderr}");
    assert!(read_results(&out).unwrap().same_data(&merged));
}
