//! The Python reader (`examples/python/grainforce_results.py`, on xarray) opens a file written by
//! the Rust writer and finds the names, dimensions, shapes, units and values the Rust side
//! expects; it also looks contacts up by grain pair (either order) and selects increments.
//!
//! Runs `python3`; if xarray or netCDF4 cannot be imported the test is skipped with a note, unless
//! the environment variable `CI` is set, where it fails.

use std::path::Path;
use std::process::Command;

use grainforce::output::netcdf::{
    write_results, ContactKey, ContactRecordOut, GrainRecord, IncrementRecord, ResultsFile,
    ResultsMeta,
};
use grainforce::tensor::{Mat3, Vec3};
use serde_json::{json, Value};

fn python_ok() -> bool {
    Command::new("python3")
        .args(["-c", "import xarray, netCDF4"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

/// Three increments of a small packing (2D or 3D): grains 1–4 (4 only from increment 2), contacts 1-2,
/// 2-3, 1-zmax, and 1-4 from increment 2; values generated so that each is distinct.
fn results(dim: usize) -> ResultsFile {
    // In 2D the z components are not stored: make them zero.
    let v = |x: f64, y: f64, z: f64| Vec3::new(x, y, if dim == 2 { 0.0 } else { z });
    let diag = |x: f64, y: f64, z: f64| Mat3::from_diagonal(&v(x, y, z));
    let normal = if dim == 2 { Vec3::y() } else { Vec3::z() };
    let mut meta = ResultsMeta::new("python reader test", "beads-py", "cargo test python_reader");
    meta.flag_rule = "misfit > 3".into();
    let mut incs = Vec::new();
    for k in 1..=3i64 {
        let mut inc = IncrementRecord::new(100 + k);
        let s = -1.0e6 * k as f64;
        inc.applied_load = Some(250.0 * k as f64);
        inc.macro_stress_applied = (k != 2).then(|| diag(0.3 * s, 0.3 * s, s));
        inc.macro_stress_measured = diag(0.31 * s, 0.29 * s, 1.02 * s);
        inc.macro_stress_reconstructed = diag(0.3 * s, 0.3 * s, 0.99 * s);
        inc.n_grains = 3 + (k > 1) as i64;
        inc.n_contacts = 3 + (k > 1) as i64;
        inc.n_unknowns = 7 + 3 * (k > 1) as i64;
        inc.n_equations = 12 * inc.n_grains;
        inc.rank = inc.n_unknowns;
        inc.relative_residual = 1e-3 / k as f64;
        for g in 1..=(3 + (k > 1) as i64) {
            let mut r = GrainRecord::new(g, v(g as f64 * 1e-3, 0.0, k as f64 * 1e-4), 4.0e-9);
            r.stress_measured = (g != 2 || k != 1).then(|| diag(1.0, 2.0, s + g as f64));
            r.stress_reconstructed = Some(diag(1.5, 2.5, s - g as f64));
            r.misfit = Some(0.5 * g as f64);
            r.flagged = Some(g == 3);
            inc.grains.push(r);
        }
        let mut keys = vec![
            ContactKey::grains(1, 2),
            ContactKey::grains(2, 3),
            ContactKey::boundary(1, "zmax"),
        ];
        if k > 1 {
            keys.push(ContactKey::grains(1, 4));
        }
        for (c, key) in keys.into_iter().enumerate() {
            let f = v(
                0.5 * c as f64,
                -0.25 * k as f64,
                -10.0 * (c + 1) as f64 * k as f64,
            );
            inc.contacts.push(ContactRecordOut::new(
                key,
                v(c as f64 * 1e-3, 1e-3, 2e-3),
                Some(normal),
                Some(f),
                None,
            ));
        }
        incs.push(inc);
    }
    ResultsFile::from_increments(meta, dim, incs).unwrap()
}

const XYZ: [&str; 3] = ["x", "y", "z"];

fn expected(r: &ResultsFile, plot: &Path) -> Value {
    let (ni, ng, nc, d) = (
        r.increments.len(),
        r.grain_ids.len(),
        r.contacts.len(),
        r.dim,
    );
    // Independent of the writer: the names, dimensions and units the issue asks for.
    let spec: &[(&str, &[&str], &str)] = &[
        ("increment", &["increment"], "1"),
        ("applied_load", &["increment"], "N"),
        ("grain", &["grain"], "1"),
        ("contact_grain_a", &["contact"], "1"),
        ("contact_grain_b", &["contact"], "1"),
        ("contact_boundary", &["contact"], "1"),
        ("contact_force", &["increment", "contact", "component"], "N"),
        (
            "contact_force_std",
            &["increment", "contact", "component"],
            "N",
        ),
        ("contact_normal_force", &["increment", "contact"], "N"),
        ("contact_tangential_force", &["increment", "contact"], "N"),
        ("contact_point", &["increment", "contact", "component"], "m"),
        ("contact_area", &["increment", "contact"], "m2"),
        ("grain_centroid", &["increment", "grain", "component"], "m"),
        ("grain_volume", &["increment", "grain"], "m3"),
        (
            "grain_stress_measured",
            &["increment", "grain", "row", "col"],
            "Pa",
        ),
        (
            "grain_stress_reconstructed",
            &["increment", "grain", "row", "col"],
            "Pa",
        ),
        ("grain_misfit", &["increment", "grain"], "1"),
        ("grain_flagged", &["increment", "grain"], "1"),
        ("macro_stress_measured", &["increment", "row", "col"], "Pa"),
        (
            "macro_stress_reconstructed",
            &["increment", "row", "col"],
            "Pa",
        ),
        ("macro_stress_applied", &["increment", "row", "col"], "Pa"),
        ("n_grains", &["increment"], "1"),
        ("n_contacts", &["increment"], "1"),
        ("n_unknowns", &["increment"], "1"),
        ("n_equations", &["increment"], "1"),
        ("rank", &["increment"], "1"),
        ("relative_residual", &["increment"], "1"),
        ("status", &["increment"], "1"),
    ];
    let len = |dim: &str| match dim {
        "increment" => ni,
        "grain" => ng,
        "contact" => nc,
        _ => d,
    };
    let variables: serde_json::Map<String, Value> = spec
        .iter()
        .map(|(n, dims, u)| {
            let shape: Vec<usize> = dims.iter().map(|x| len(x)).collect();
            (
                n.to_string(),
                json!({"dims": dims, "shape": shape, "units": u}),
            )
        })
        .collect();
    let num = |x: f64| if x.is_nan() { Value::Null } else { json!(x) };
    let mut values = Vec::new();
    for inc in &r.increments {
        values.push(json!({"variable": "applied_load", "sel": {"increment": inc.id}, "value": num(inc.applied_load.unwrap_or(f64::NAN))}));
        values.push(json!({"variable": "relative_residual", "sel": {"increment": inc.id}, "value": inc.relative_residual}));
        values.push(json!({"variable": "n_unknowns", "sel": {"increment": inc.id}, "value": inc.n_unknowns}));
        for (i, ri) in XYZ[..d].iter().enumerate() {
            for (j, cj) in XYZ[..d].iter().enumerate() {
                let sel = json!({"increment": inc.id, "row": ri, "col": cj});
                values.push(json!({"variable": "macro_stress_measured", "sel": sel, "value": inc.macro_stress_measured[(i, j)]}));
                values.push(json!({"variable": "macro_stress_reconstructed", "sel": sel, "value": inc.macro_stress_reconstructed[(i, j)]}));
                values.push(json!({"variable": "macro_stress_applied", "sel": sel, "value": num(inc.macro_stress_applied.map_or(f64::NAN, |m| m[(i, j)]))}));
            }
        }
        for &g in &r.grain_ids {
            let rec = inc.grains.iter().find(|x| x.id == g);
            let sel =
                json!({"increment": inc.id, "grain": g, "row": XYZ[d - 1], "col": XYZ[d - 1]});
            let zz = rec
                .and_then(|x| x.stress_measured)
                .map_or(f64::NAN, |m| m[(d - 1, d - 1)]);
            values.push(json!({"variable": "grain_stress_measured", "sel": sel, "value": num(zz)}));
            let fl = rec
                .and_then(|x| x.flagged)
                .map_or(f64::NAN, |b| b as u8 as f64);
            values.push(json!({"variable": "grain_flagged", "sel": {"increment": inc.id, "grain": g}, "value": num(fl)}));
            let v = rec.map_or(f64::NAN, |x| x.volume);
            values.push(json!({"variable": "grain_volume", "sel": {"increment": inc.id, "grain": g}, "value": num(v)}));
        }
        for key in &r.contacts {
            let rec = inc.contacts.iter().find(|x| &x.key == key);
            for (i, c) in XYZ[..d].iter().enumerate() {
                let f = rec.and_then(|x| x.force).map_or(f64::NAN, |f| f[i]);
                values.push(json!({"variable": "contact_force", "sel": {"increment": inc.id, "contact": key.to_string(), "component": c}, "value": num(f)}));
            }
            let fnorm = rec.and_then(|x| x.normal_force).unwrap_or(f64::NAN);
            values.push(json!({"variable": "contact_normal_force", "sel": {"increment": inc.id, "contact": key.to_string()}, "value": num(fnorm)}));
        }
    }
    let f = |k: usize, key: &ContactKey, i: usize| {
        r.increments[k]
            .contacts
            .iter()
            .find(|c| &c.key == key)
            .unwrap()
            .force
            .unwrap()[i]
    };
    let contacts = json!([
        {"a": 1, "b": 2, "variable": "contact_force", "increment": 102, "component": XYZ[d - 1], "value": f(1, &ContactKey::grains(1, 2), d - 1), "reversed": 0},
        {"a": 2, "b": 1, "variable": "contact_force", "increment": 102, "component": XYZ[d - 1], "value": -f(1, &ContactKey::grains(1, 2), d - 1), "reversed": 1},
        {"a": 1, "b": "zmax", "variable": "contact_force", "increment": 103, "component": "y", "value": f(2, &ContactKey::boundary(1, "zmax"), 1), "reversed": 0},
        {"a": 4, "b": 1, "variable": "contact_force", "increment": 101, "component": "x", "value": Value::Null, "reversed": 1},
    ]);
    let present: Vec<Value> = r
        .increments
        .iter()
        .map(|inc| {
            json!({
                "increment": inc.id,
                "grains": inc.grains.iter().map(|g| g.id).collect::<Vec<_>>(),
                "contacts": inc.contacts.iter().map(|c| c.key.to_string()).collect::<Vec<_>>(),
            })
        })
        .collect();
    json!({
        "dims": {"increment": ni, "grain": ng, "contact": nc, "component": d, "row": d, "col": d},
        "variables": variables,
        "global_attributes": {"title": r.meta.title, "campaign": r.meta.campaign, "source": r.meta.source, "history": r.meta.history, "Conventions": "CF-1.10"},
        "values": values,
        "contacts": contacts,
        "present": present,
        "plot": plot,
    })
}

#[test]
fn xarray_reads_what_rust_wrote() {
    if !python_ok() {
        if std::env::var_os("CI").is_some() {
            panic!(
                "python3 with xarray and netCDF4 is required in CI (pip install xarray netCDF4)"
            );
        }
        eprintln!(
            "skipping xarray_reads_what_rust_wrote: python3 -c 'import xarray, netCDF4' failed"
        );
        return;
    }
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/python/grainforce_results.py"
    );
    let check = |nc: &Path, js: &Path| {
        let out = Command::new("python3")
            .arg(script)
            .arg("--check")
            .arg(nc)
            .arg(js)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        (out.status.success(), text)
    };
    let dir = tempfile::tempdir().unwrap();
    for dim in [3, 2] {
        let nc = dir.path().join(format!("results{dim}d.nc"));
        let js = dir.path().join(format!("expected{dim}d.json"));
        let png = dir.path().join(format!("macro{dim}d.png"));
        let r = results(dim);
        write_results(&nc, &r).unwrap();
        std::fs::write(
            &js,
            serde_json::to_string_pretty(&expected(&r, &png)).unwrap(),
        )
        .unwrap();
        let (ok, text) = check(&nc, &js);
        assert!(
            ok && text.contains("0 failure(s)"),
            "{dim}D: the Python reader disagrees with the Rust writer:\n{text}"
        );
        if dim == 3 {
            // The check must look at something: wrong expectations fail.
            let mut bad = expected(&r, &png);
            bad["values"][0]["value"] = json!(-1.0);
            bad["variables"]["contact_force"]["units"] = json!("kN");
            std::fs::write(&js, serde_json::to_string(&bad).unwrap()).unwrap();
            let (ok, text) = check(&nc, &js);
            assert!(
                !ok && text.contains("contact_force: units") && text.contains("applied_load"),
                "{text}"
            );
        }
    }
}

#[test]
fn ncdump_reads_the_header_if_installed() {
    let Ok(probe) = Command::new("ncdump").output() else {
        eprintln!("skipping: ncdump not installed");
        return;
    };
    let _ = probe;
    let dir = tempfile::tempdir().unwrap();
    let nc = dir.path().join("results.nc");
    write_results(&nc, &results(3)).unwrap();
    let out = Command::new("ncdump").arg("-h").arg(&nc).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("double contact_force(increment, contact, component)"),
        "{text}"
    );
    assert!(text.contains("increment = UNLIMITED"), "{text}");
}
