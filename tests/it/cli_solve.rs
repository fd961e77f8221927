//! `grainforce solve` run as a user would: tables in, forces table and summary out.

use std::path::Path;
use std::process::Command;

use crate::common::*;
use grainforce::fabric::tables;

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_grainforce"))
}

/// Reads a forces.csv back: (fx, fy, fz) per row, in file order.
fn read_forces(p: &Path) -> Vec<grainforce::tensor::Vec3> {
    let t = tables::Table::read(p, &["contact", "grain_a", "grain_b", "fx", "fy", "fn", "ft"], &["fz"]).unwrap();
    t.rows().map(|r| grainforce::tensor::Vec3::new(r.f64("fx").unwrap(), r.f64("fy").unwrap(), r.opt_f64("fz").unwrap().unwrap_or(0.0))).collect()
}

#[test]
fn solve_dem_tables_in_millimetres() {
    let s = load_dem("triaxial3d-300-step01.json");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Write the tables in SI, then rewrite them in mm / MPa to exercise the declared units.
    tables::write_grains(&d.join("g_si.csv"), &s.fabric, "dem").unwrap();
    tables::write_contacts(&d.join("c_si.csv"), &s.fabric, "dem").unwrap();
    tables::write_stress(&d.join("s_si.csv"), &s.fabric, &s.stresses, "dem").unwrap();
    tables::write_boundaries(&d.join("b_si.toml"), &s.fabric, "dem").unwrap();
    scale_csv(&d.join("g_si.csv"), &d.join("grains.csv"), &[("x", 1e3), ("y", 1e3), ("z", 1e3), ("volume", 1e9)]);
    scale_csv(&d.join("c_si.csv"), &d.join("contacts.csv"), &[("x", 1e3), ("y", 1e3), ("z", 1e3)]);
    scale_csv(&d.join("s_si.csv"), &d.join("stress.csv"), &[("sxx", 1e-6), ("syy", 1e-6), ("szz", 1e-6), ("syz", 1e-6), ("sxz", 1e-6), ("sxy", 1e-6)]);
    let b = std::fs::read_to_string(d.join("b_si.toml")).unwrap();
    // Areas are in length unit²: convert them too.
    let b: String = b
        .lines()
        .map(|l| match l.strip_prefix("area = ") {
            Some(v) => format!("area = {:?}", v.parse::<f64>().unwrap() * 1e6),
            None => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(d.join("boundaries.toml"), b).unwrap();
    let vol_mm3 = s.volume * 1e9;
    let out = bin()
        .current_dir(d)
        .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "--boundaries", "boundaries.toml"])
        .args(["--length-unit", "mm", "--stress-unit", "MPa", "--force-unit", "N", "--volume", &vol_mm3.to_string()])
        .args(["-o", "forces.csv", "--summary", "summary.json"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}\n{}", stdout, String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("rank              1721 of 1721"), "{stdout}");
    let f = read_forces(&d.join("forces.csv"));
    assert_eq!(f.len(), s.truth.len());
    assert!(max_rel_error(&f, &s.truth) < 1e-8);
    let js: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("summary.json")).unwrap()).unwrap();
    assert_summary_schema(&js);
    assert_eq!((js["status"].as_str(), js["message"].is_null()), (Some("ok"), true));
    assert_eq!(js["unknowns"], 1721);
    let rec = js["macro_stress_reconstructed"][1][1].as_f64().unwrap();
    assert!((rec - s.boundary_stress[(1, 1)]).abs() < 1e-6 * s.boundary_stress.norm(), "{rec}");
}

/// The four input tables of a DEM state in `d` (SI): grains.csv, contacts.csv, stress.csv,
/// boundaries.toml.
fn write_tables(d: &Path, s: &DemState) {
    tables::write_grains(&d.join("grains.csv"), &s.fabric, "dem").unwrap();
    tables::write_contacts(&d.join("contacts.csv"), &s.fabric, "dem").unwrap();
    tables::write_stress(&d.join("stress.csv"), &s.fabric, &s.stresses, "dem").unwrap();
    tables::write_boundaries(&d.join("boundaries.toml"), &s.fabric, "dem").unwrap();
}

/// Copies a CSV, multiplying the named columns.
fn scale_csv(src: &Path, dst: &Path, factors: &[(&str, f64)]) {
    let text = std::fs::read_to_string(src).unwrap();
    let mut header: Vec<String> = Vec::new();
    let mut out = String::new();
    for line in text.lines() {
        if line.starts_with('#') {
            continue;
        }
        if header.is_empty() {
            header = line.split(',').map(String::from).collect();
            out.push_str(line);
            out.push('\n');
            continue;
        }
        let fields: Vec<String> = line
            .split(',')
            .enumerate()
            .map(|(i, v)| match factors.iter().find(|(c, _)| *c == header[i]) {
                Some((_, k)) if !v.is_empty() => format!("{:?}", v.parse::<f64>().unwrap() * k),
                _ => v.to_string(),
            })
            .collect();
        out.push_str(&fields.join(","));
        out.push('\n');
    }
    std::fs::write(dst, out).unwrap();
}

#[test]
fn solve_reports_bad_input_with_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("g.csv"), "grain,x,y,z,volume\n1,0,0,0,1\n2,1,0,0,1\n").unwrap();
    std::fs::write(d.join("c.csv"), "contact,grain_a,grain_b,x,y,z\n1,1,3,0.5,0,0\n").unwrap();
    std::fs::write(d.join("s.csv"), "grain,sxx,syy,szz,syz,sxz,sxy\n1,0,0,0,0,0,0\n").unwrap();
    let out = bin().current_dir(d).args(["solve", "--grains", "g.csv", "--contacts", "c.csv", "--stress", "s.csv", "-o", "f.csv"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("c.csv:2: column 'grain_b': contact 1 names grain 3 which is not in the grains table"), "{err}");
    assert!(!d.join("f.csv").exists());
}

#[test]
fn conic_solvers_agree_on_dem_tables() {
    // YADE's triaxial state, no-tension estimator: the interior point (reference) and ADMM from the
    // command line give the same forces, and the summary says which solver ran.
    let s = load_dem("triaxial3d-300-step01.json");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_tables(d, &s);
    let mut forces = Vec::new();
    for solver in ["clarabel", "admm"] {
        let out = bin()
            .current_dir(d)
            .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "--boundaries", "boundaries.toml"])
            .args(["--method", "conic", "--conic-solver", solver, "-o", &format!("f_{solver}.csv"), "--summary", &format!("s_{solver}.json")])
            .output()
            .unwrap();
        assert!(out.status.success(), "{solver}: {}", String::from_utf8_lossy(&out.stderr));
        let js: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join(format!("s_{solver}.json"))).unwrap()).unwrap();
        let status = js["conic_status"].as_str().unwrap_or("").to_string();
        eprintln!("{solver}: {status}");
        assert_eq!(status.contains("ADMM"), solver == "admm", "{solver}: {status}");
        forces.push(read_forces(&d.join(format!("f_{solver}.csv"))));
    }
    let num: f64 = forces[0].iter().zip(&forces[1]).map(|(a, b)| (a - b).norm_squared()).sum();
    let den: f64 = forces[0].iter().map(|a| a.norm_squared()).sum();
    let d = (num / den).sqrt();
    eprintln!("ADMM vs clarabel on the DEM tables: {d:.2e}; ADMM vs YADE {:.2e}", max_rel_error(&forces[1], &s.truth));
    assert!(d < 1e-4, "ADMM vs clarabel on the DEM tables: {d:.2e}");
    // Both are close to YADE's forces (noise-free stresses: the truth is admissible).
    assert!(max_rel_error(&forces[1], &s.truth) < 1e-3);
}

#[test]
fn factors_over_the_memory_budget_are_refused_with_what_to_do() {
    // YADE's triaxial state. With a budget of 64 KiB no sparse factor fits: the automatic least
    // squares falls back to CGLS (no factor) and gives the same forces; the factorising paths
    // asked for by name stop before factorising, with the sizes and the remedy, and write nothing.
    let s = load_dem("triaxial3d-300-step01.json");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_tables(d, &s);
    let run = |budget: &str, extra: &[&str], out: &str| {
        bin()
            .current_dir(d)
            .env("GRAINFORCE_MEMORY_BUDGET", budget)
            .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "--boundaries", "boundaries.toml"])
            .args(extra)
            .args(["-o", out])
            .output()
            .unwrap()
    };
    let o = run("64K", &[], "auto.csv");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let auto = read_forces(&d.join("auto.csv"));
    assert!(max_rel_error(&auto, &s.truth) < 1e-6, "{}", max_rel_error(&auto, &s.truth));
    let o = run("8G", &[], "lifted.csv");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(max_rel_error(&read_forces(&d.join("lifted.csv")), &s.truth) < 1e-8);
    for (extra, what, remedy) in [
        (&["--backend", "normal"][..], "least-squares solve by Cholesky (--backend normal)", "--backend iterative"),
        (&["--method", "equilibrium"][..], "equilibrium estimator (KKT LDLᵀ)", "--method lsq"),
    ] {
        let o = run("64K", extra, "refused.csv");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{extra:?}: refused");
        assert!(err.contains(what) && err.contains("GRAINFORCE_MEMORY_BUDGET=64K") && err.contains("KiB") && err.contains(remedy), "{extra:?}: {err}");
        assert!(!d.join("refused.csv").exists(), "{extra:?}: nothing written");
        let o = run("8G", extra, "ok.csv");
        assert!(o.status.success(), "{extra:?} within the budget: {}", String::from_utf8_lossy(&o.stderr));
    }
    // The interior point's KKT factor: refused when asked for by name; `auto` (clarabel at this
    // size) goes to the ADMM instead, says why, and gives the same forces.
    let conic = ["--method", "conic", "--friction", "0.5"];
    let o = run("64K", &[&conic[..], &["--conic-solver", "clarabel"]].concat(), "refused.csv");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("conic solve by clarabel (LDLᵀ of its KKT system)") && err.contains("--conic-solver admm") && err.contains("GRAINFORCE_MEMORY_BUDGET=64K"), "{err}");
    assert!(!d.join("refused.csv").exists());
    let o = bin()
        .current_dir(d)
        .env("GRAINFORCE_MEMORY_BUDGET", "64K")
        .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "--boundaries", "boundaries.toml"])
        .args(conic)
        .args(["-o", "fallback.csv", "--summary", "fallback.json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let js: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("fallback.json")).unwrap()).unwrap();
    let status = js["conic_status"].as_str().unwrap_or("");
    assert!(status.contains("ADMM over grains") && status.contains("clarabel's KKT factor would take") && status.contains("ADMM instead"), "{status}");
    let o = run("8G", &[&conic[..], &["--conic-solver", "clarabel"]].concat(), "clarabel.csv");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (a, b) = (read_forces(&d.join("fallback.csv")), read_forces(&d.join("clarabel.csv")));
    let num: f64 = a.iter().zip(&b).map(|(a, b)| (a - b).norm_squared()).sum();
    let den: f64 = b.iter().map(|b| b.norm_squared()).sum();
    assert!((num / den).sqrt() < 1e-4, "ADMM fallback vs clarabel: {:.2e}", (num / den).sqrt());
}

/// `grainforce synth --dim 2` with its default `--stress` (two principal stresses in 2D; it used
/// to insist on the 3D default's three), then `solve` on its tables recovers the true forces.
#[test]
fn synth_in_2d_with_the_defaults_then_solve_recovers_the_forces() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = bin().args(["synth", "--grains", "40", "--dim", "2", "-o"]).arg(d).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // The thickness the tables lack is in the hint and in their headers.
    assert!(String::from_utf8_lossy(&out.stdout).contains("boundaries.toml --thickness 0.001 -o forces.csv"), "{}", String::from_utf8_lossy(&out.stdout));
    assert!(std::fs::read_to_string(d.join("grains.csv")).unwrap().contains("# 2D, thickness 0.001 m: give it to solve as --thickness 0.001"));
    let f = d.join("forces.csv");
    let out = bin()
        .arg("solve")
        .args(["--grains", d.join("grains.csv").to_str().unwrap()])
        .args(["--contacts", d.join("contacts.csv").to_str().unwrap()])
        .args(["--stress", d.join("stress.csv").to_str().unwrap()])
        .args(["--boundaries", d.join("boundaries.toml").to_str().unwrap()])
        .args(["--quiet", "-o"])
        .arg(&f)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (got, truth) = (read_forces(&f), read_forces(&d.join("forces_true.csv")));
    assert_eq!(got.len(), truth.len());
    let scale = truth.iter().map(|v| v.norm()).fold(0.0, f64::max);
    let worst = got.iter().zip(&truth).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max);
    assert!(worst < 1e-8 * scale, "{worst:e} of {scale:e}");
    // The 2D boundary stress is the default's first two principal values.
    let bad = bin().args(["synth", "--grains", "40", "--dim", "2", "--stress=-1e5,-1.6e5,-1e5", "-o"]).arg(d.join("x")).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("give 2 principal stresses"));
}

/// A conic solve of contacts without normals is bad input (exit 2), naming what to add.
#[test]
fn a_conic_solve_without_contact_normals_is_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = bin().args(["synth", "--grains", "30", "-q", "-o"]).arg(d).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // Drop the nx, ny, nz columns (the last three).
    let text = std::fs::read_to_string(d.join("contacts.csv")).unwrap();
    let stripped: String = text
        .lines()
        .map(|l| if l.starts_with('#') { l.to_string() } else { l.split(',').take(6).collect::<Vec<_>>().join(",") })
        .map(|l| l + "\n")
        .collect();
    assert!(stripped.contains("\ncontact,grain_a,grain_b,x,y,z\n"), "{stripped}");
    std::fs::write(d.join("contacts.csv"), stripped).unwrap();
    let out = bin()
        .current_dir(d)
        .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "--boundaries", "boundaries.toml"])
        .args(["--method", "conic", "--friction", "0.5", "-q", "-o", "f.csv"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("the conic solve needs contact normals") && err.contains("give nx,ny(,nz) in contacts.csv"), "{err}");
    assert!(!d.join("f.csv").exists());
}

/// An unknown column in the grains table names the required columns as required.
#[test]
fn an_unknown_grains_column_lists_the_required_ones() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("grains.csv"), "grain,x,y,z,volume,colour\n1,0,0,0,1,red\n").unwrap();
    let out = bin()
        .current_dir(d)
        .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "-o", "f.csv"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("grains.csv:1: column 'colour': unknown column 'colour': expected grain,x,y,z,volume (optional: radius,"), "{err}");
}

/// `synth --corrupt` says which grains it corrupted and writes the stresses before noise and
/// corruption: the corrupted grains' stresses are `--corrupt-factor` times the true ones, every
/// other grain's differs from the truth by the noise only.
#[test]
fn synth_writes_the_corrupted_grains_and_the_true_stresses() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = bin().args(["synth", "--grains", "200", "--seed", "4", "--noise", "0.01", "--corrupt", "7", "--corrupt-factor", "5", "-q", "-o"]).arg(d).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let ids: Vec<i64> = tables::Table::read(&d.join("corrupted.csv"), &["grain"], &[]).unwrap().rows().map(|r| r.i64("grain").unwrap()).collect();
    assert_eq!(ids.len(), 7, "{ids:?}");
    let cols = ["grain", "sxx", "syy", "szz", "syz", "sxz", "sxy"];
    let read = |f: &str| -> std::collections::BTreeMap<i64, Vec<f64>> {
        tables::Table::read(&d.join(f), &cols, &["std"]).unwrap().rows().map(|r| (r.i64("grain").unwrap(), cols[1..].iter().map(|c| r.f64(c).unwrap()).collect())).collect()
    };
    let (meas, truth) = (read("stress.csv"), read("stress_true.csv"));
    assert_eq!(meas.len(), truth.len());
    let std = tables::Table::read(&d.join("stress.csv"), &cols, &["std"]).unwrap().rows().next().unwrap().f64("std").unwrap();
    assert!(std > 0.0);
    for (g, t) in &truth {
        let m = &meas[g];
        let dev = m.iter().zip(t).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        if ids.contains(g) {
            // σ_measured = 5 σ_true + noise: far from the truth.
            assert!(dev > 0.5 * t.iter().map(|v| v.abs()).fold(0.0, f64::max), "grain {g} corrupted but {m:?} ≈ {t:?}");
        } else {
            // Noise only: within 6 of its standard deviations.
            assert!(dev < 6.0 * std, "grain {g}: {m:?} against {t:?} (std {std})");
        }
    }
    // Without --corrupt the list is there and empty.
    let out = bin().args(["synth", "--grains", "30", "-q", "-o"]).arg(d.join("clean")).output().unwrap();
    assert!(out.status.success());
    assert_eq!(tables::Table::read(&d.join("clean/corrupted.csv"), &["grain"], &[]).unwrap().rows().count(), 0);
}

/// On a smooth wall the force is along the wall's normal, whatever normal the contacts table
/// gives for the contact (an image's estimate is a few degrees off): `fn` is the force's magnitude
/// and `ft` zero, not |f| sin(error).
#[test]
fn a_smooth_wall_contact_has_no_tangential_force_whatever_its_table_normal() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = bin().args(["synth", "--grains", "60", "--seed", "2", "-q", "-o"]).arg(d).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::read_to_string(d.join("boundaries.toml")).unwrap().contains("smooth = true"));
    // Tilt every wall contact's normal by about 5°.
    let text = std::fs::read_to_string(d.join("contacts.csv")).unwrap();
    let mut tilted = 0;
    let out: String = text
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            if l.starts_with('#') || f[0] == "contact" || f[2].parse::<i64>().is_ok() {
                return l.to_string() + "\n";
            }
            tilted += 1;
            let n: Vec<f64> = f[6..9].iter().map(|v| v.parse().unwrap()).collect();
            let t = [n[0] + 0.06, n[1] + 0.05, n[2] - 0.04];
            let len = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
            assert_eq!(f.len(), 9, "contact,grain_a,grain_b,x,y,z,nx,ny,nz: {l}");
            format!("{},{},{},{}\n", f[..6].join(","), t[0] / len, t[1] / len, t[2] / len)
        })
        .collect();
    assert!(tilted > 5, "{tilted} wall contacts");
    std::fs::write(d.join("contacts.csv"), out).unwrap();
    let o = bin()
        .current_dir(d)
        .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "--boundaries", "boundaries.toml", "-q", "-o", "f.csv"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = tables::Table::read(&d.join("f.csv"), &["contact", "grain_a", "grain_b", "fx", "fy", "fz", "fn", "ft"], &[]).unwrap();
    let mut walls = 0;
    for r in t.rows() {
        if r.text("grain_b").parse::<i64>().is_ok() {
            continue;
        }
        walls += 1;
        let f = grainforce::tensor::Vec3::new(r.f64("fx").unwrap(), r.f64("fy").unwrap(), r.f64("fz").unwrap());
        let (fnn, ft) = (r.f64("fn").unwrap(), r.f64("ft").unwrap());
        assert!(ft <= 1e-12 * f.norm(), "wall contact {}: ft = {ft} of |f| = {}", r.text("contact"), f.norm());
        assert!((fnn.abs() - f.norm()).abs() <= 1e-12 * f.norm(), "fn {fnn} against |f| {}", f.norm());
    }
    assert_eq!(walls, tilted);
}

/// A `--summary` JSON against `schemas/summary.schema.json`: every required key there, nothing
/// else, and each value of a type the schema allows (a subset of JSON Schema: `type` only).
fn assert_summary_schema(js: &serde_json::Value) {
    let schema: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/schemas/summary.schema.json")).unwrap()).unwrap();
    let obj = js.as_object().expect("an object");
    let required: Vec<&str> = schema["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    let mut keys: Vec<&str> = obj.keys().map(String::as_str).collect();
    let mut want = required.clone();
    keys.sort_unstable();
    want.sort_unstable();
    assert_eq!(keys, want, "the summary's keys are the schema's required ones");
    for (k, v) in obj {
        let ty = &schema["properties"][k]["type"];
        let types: Vec<&str> = match ty {
            serde_json::Value::String(s) => vec![s.as_str()],
            serde_json::Value::Array(a) => a.iter().map(|t| t.as_str().unwrap()).collect(),
            _ => panic!("{k}: no type in the schema"),
        };
        let is = match v {
            serde_json::Value::Null => "null",
            serde_json::Value::Bool(_) => "boolean",
            serde_json::Value::Number(n) if n.is_i64() || n.is_u64() => "integer",
            serde_json::Value::Number(_) => "number",
            serde_json::Value::String(_) => "string",
            serde_json::Value::Array(_) => "array",
            serde_json::Value::Object(_) => "object",
        };
        assert!(types.contains(&is) || (is == "integer" && types.contains(&"number")), "{k} = {v}: a {is}, the schema allows {types:?}");
    }
}

/// A rank-deficient solve (two grains joined by four coplanar contacts on one line of normals:
/// three of their forces are not determined) exits 1 without forces.csv, and its --summary says
/// why, with the structural counts and the rank.
#[test]
fn a_rank_deficient_solve_writes_its_summary() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("grains.csv"), "grain,x,y,z,volume\n1,0,0,0,1e-9\n2,0.002,0,0,1e-9\n").unwrap();
    std::fs::write(
        d.join("contacts.csv"),
        "contact,grain_a,grain_b,x,y,z,nx,ny,nz\n0,1,2,0.001,0,0,1,0,0\n1,1,2,0.001,0.0001,0,1,0,0\n2,1,2,0.001,-0.0001,0,1,0,0\n3,1,2,0.001,0,0.0001,1,0,0\n",
    )
    .unwrap();
    std::fs::write(d.join("stress.csv"), "grain,sxx,syy,szz,syz,sxz,sxy\n1,-1e5,0,0,0,0,0\n2,-1e5,0,0,0,0,0\n").unwrap();
    let out = bin()
        .current_dir(d)
        .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "--volume", "4e-9", "-o", "f.csv", "--summary", "s.json"])
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("rank deficient"), "{stderr}");
    assert!(stdout.contains("rank              9 of 12 (deficient)"), "{stdout}");
    assert!(!d.join("f.csv").exists());
    let js: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("s.json")).unwrap()).unwrap();
    assert_summary_schema(&js);
    assert_eq!(js["status"], "rank_deficient");
    assert!(js["message"].as_str().unwrap().contains("rank 9 of 12"), "{js}");
    assert_eq!((js["grains"].as_u64(), js["contacts"].as_u64(), js["unknowns"].as_u64(), js["rank"].as_u64()), (Some(2), Some(4), Some(12), Some(9)));
    assert!(js["relative_residual"].is_null() && js["macro_stress_reconstructed"].is_null());
    // What needs no solution is there: Ω, and Eq. 11's ⟨σ⟩ = (1e-9 · 2 · (−1e5)) / 4e-9 in xx.
    assert_eq!(js["volume"].as_f64(), Some(4e-9));
    let sxx = js["macro_stress_measured"][0][0].as_f64().unwrap();
    assert!((sxx + 0.5e5).abs() < 1e-6, "{sxx}");
}

/// Finite but absurd magnitudes are bad input, located (they used to give infinite forces with
/// exit 0): a stress of 1e170 Pa, a grain volume of 1e200 m³. An output that is a directory is
/// refused before the solve.
#[test]
fn absurd_magnitudes_and_a_directory_output_are_refused_up_front() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = bin().args(["synth", "--grains", "30", "-q", "-o"]).arg(d).output().unwrap();
    assert!(out.status.success());
    let solve = |grains: &str, stress: &str, o: &str| {
        bin().current_dir(d).args(["solve", "--grains", grains, "--contacts", "contacts.csv", "--stress", stress, "--boundaries", "boundaries.toml", "-q", "-o", o]).output().unwrap()
    };
    let replace_first_value = |file: &str, col: usize, with: &str| -> (String, usize) {
        let text = std::fs::read_to_string(d.join(file)).unwrap();
        let mut line_no = 0;
        let mut done = false;
        let mut out = String::new();
        for (i, l) in text.lines().enumerate() {
            if !done && !l.starts_with('#') && l.split(',').next().is_some_and(|f| f.parse::<i64>().is_ok()) {
                let mut f: Vec<&str> = l.split(',').collect();
                f[col] = with;
                out += &f.join(",");
                line_no = i + 1;
                done = true;
            } else {
                out += l;
            }
            out += "\n";
        }
        let name = format!("bad_{file}");
        std::fs::write(d.join(&name), out).unwrap();
        (name, line_no)
    };
    let (stress, line) = replace_first_value("stress.csv", 1, "1e170");
    let o = solve("grains.csv", &stress, "f.csv");
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains(&format!("bad_stress.csv:{line}: column 'sxx'")) && e.contains("beyond ±1e15 Pa") && e.contains("stress unit"), "{e}");
    let (grains, line) = replace_first_value("grains.csv", 4, "1e200");
    let o = solve(&grains, "stress.csv", "f.csv");
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains(&format!("bad_grains.csv:{line}: column 'volume'")) && e.contains("check the length unit"), "{e}");
    assert!(!d.join("f.csv").exists());
    std::fs::create_dir(d.join("out.csv")).unwrap();
    let o = solve("grains.csv", "stress.csv", "out.csv");
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("is a directory: give a file name"), "{e}");
}

/// Options that would be ignored are refused (as --friction without --method conic is), so that
/// a user learns the run did not do what was asked.
#[test]
fn options_that_do_not_apply_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    assert!(bin().args(["synth", "--grains", "30", "-q", "-o"]).arg(d).output().unwrap().status.success());
    for (extra, needle) in [
        (&["--tikhonov", "0.1"][..], "--tikhonov only applies to --method conic"),
        (&["--conic-solver", "admm"][..], "--conic-solver only applies to --method conic"),
        (&["--friction", "0.5"][..], "--friction only applies to --method conic"),
        (&["--thickness", "0.001"][..], "--thickness is for 2D tables"),
    ] {
        let o = bin()
            .current_dir(d)
            .args(["solve", "--grains", "grains.csv", "--contacts", "contacts.csv", "--stress", "stress.csv", "--boundaries", "boundaries.toml", "-q", "-o", "f.csv"])
            .args(extra)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {e}");
        assert!(e.contains(needle), "{extra:?}: {e}");
        assert!(!d.join("f.csv").exists());
    }
}
