//! `grainforce run` and `grainforce merge` end to end: generated campaigns (exact forces known)
//! written as tables and a manifest, run by the binary, checked in the netCDF file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use grainforce::fabric::{tables, Dim};
use grainforce::output::netcdf::{read_results, status, ContactKey, ResultsFile};
use grainforce::synth::{generate_loads, Admissibility, Synthetic, SynthParams};
use grainforce::tensor::{Mat3, Vec3};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_grainforce"))
}

fn run(dir: &Path, args: &[&str]) -> Output {
    bin().current_dir(dir).args(args).output().unwrap()
}

fn text(o: &Output) -> String {
    format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// A campaign of `loads.len()` increments on one generated packing, with exact grain stresses
/// (so least squares recovers the true forces): `fabric/grains.csv`, `fabric/contacts.csv`,
/// `incNNN/stress.csv`, `campaign.toml`. `extra` is appended to the manifest (more increments).
fn write_campaign(dir: &Path, dim: Dim, grains: usize, loads: &[Mat3], extra: &str) -> Vec<Synthetic> {
    let p = SynthParams { dim, n_grains: grains, seed: 7, admissibility: Admissibility::EquilibriumOnly, relax_iterations: 1500, ..SynthParams::default() };
    write_campaign_with(dir, p, loads, extra)
}

fn write_campaign_with(dir: &Path, p: SynthParams, loads: &[Mat3], extra: &str) -> Vec<Synthetic> {
    let dim = p.dim;
    let seq = generate_loads(&p, loads).unwrap();
    let f = &seq[0].fabric;
    std::fs::create_dir_all(dir.join("fabric")).unwrap();
    tables::write_grains(&dir.join("fabric/grains.csv"), f, "test").unwrap();
    tables::write_contacts(&dir.join("fabric/contacts.csv"), f, "test").unwrap();
    let n = dim.n();
    let v = |x: &Vec3| (0..n).map(|k| format!("{:?}", x[k])).collect::<Vec<_>>().join(", ");
    let mut m = format!("[campaign]\nname = \"generated\"\ndimensions = {n}\nlength_unit = \"m\"\nstress_unit = \"Pa\"\nforce_unit = \"N\"\n");
    if dim == Dim::Two {
        m += &format!("thickness = {:?}\n", p.thickness);
    }
    for b in &f.boundaries {
        m += &format!("\n[[boundary]]\nname = \"{}\"\nnormal = [{}]\nsmooth = true\narea = {:?}\n", b.name, v(&b.normal), b.area.unwrap());
    }
    for (k, s) in seq.iter().enumerate() {
        std::fs::create_dir_all(dir.join(format!("inc{k:03}"))).unwrap();
        tables::write_stress(&dir.join(format!("inc{k:03}/stress.csv")), &s.fabric, &s.stresses, "test").unwrap();
        let zmax = s.fabric.boundaries.iter().position(|b| b.name == if n == 3 { "zmax" } else { "ymax" }).unwrap();
        let load = s.fabric.boundaries[zmax].total_force.unwrap().norm();
        let totals: Vec<String> = s.fabric.boundaries.iter().map(|b| format!("{} = [{}]", b.name, v(&b.total_force.unwrap()))).collect();
        m += &format!(
            "\n[[increment]]\nid = {k}\ngrains = \"fabric/grains.csv\"\ncontacts = \"fabric/contacts.csv\"\nstress = \"inc{k:03}/stress.csv\"\nvolume = {:?}\napplied_load = {load:?}\nboundary_force = {{ {} }}\n",
            s.volume,
            totals.join(", ")
        );
    }
    m += extra;
    std::fs::write(dir.join("campaign.toml"), m).unwrap();
    seq
}

fn loads(dim: Dim, k: usize) -> Vec<Mat3> {
    (0..k)
        .map(|i| {
            let a = -1e5 * (1.0 + 0.25 * i as f64);
            match dim {
                Dim::Three => Mat3::from_diagonal(&Vec3::new(-1e5, -1e5, a)),
                Dim::Two => Mat3::from_diagonal(&Vec3::new(-1e5, a, 0.0)),
            }
        })
        .collect()
}

fn truth_by_key(s: &Synthetic) -> HashMap<ContactKey, Vec3> {
    s.fabric.contacts.iter().zip(&s.true_forces).map(|(c, f)| (ContactKey::of(&s.fabric, c), *f)).collect()
}

/// The recovered forces of every increment equal the truth; ids, counts and the macro stress
/// are those of the generated campaign.
fn check_against_truth(r: &ResultsFile, seq: &[Synthetic]) {
    assert_eq!(r.increment_ids(), (0..seq.len() as i64).collect::<Vec<_>>());
    for (inc, s) in r.increments.iter().zip(seq) {
        assert_eq!(inc.status, status::OK, "increment {}: {}", inc.id, inc.message);
        assert_eq!(inc.n_grains as usize, s.fabric.grains.len());
        assert_eq!(inc.n_contacts as usize, s.fabric.contacts.len());
        assert_eq!(inc.rank, inc.n_unknowns, "full rank");
        let truth = truth_by_key(s);
        let scale = s.true_forces.iter().map(|f| f.norm()).fold(0.0, f64::max);
        let mut worst = 0.0f64;
        for c in &inc.contacts {
            let t = truth[&c.key];
            worst = worst.max((c.force.unwrap() - t).norm() / scale);
            let n = c.normal.unwrap();
            assert!((c.normal_force.unwrap() + t.dot(&n)).abs() <= 1e-7 * scale, "fn positive in compression");
        }
        assert!(worst < 1e-7, "increment {}: worst force error {worst:e} of the largest force", inc.id);
        // Eq. 12 with the recovered forces is Eq. 12 with the true ones; its diagonal is the
        // boundary stress the packing was loaded with (wall totals over areas). Off-diagonal
        // terms need not vanish: the wall pressures are not uniform.
        let d = s.fabric.dim.n();
        let sig = inc.macro_stress_reconstructed;
        let exact = grainforce::diagnostics::macro_stress_reconstructed(&s.fabric, &s.true_forces, s.volume);
        let applied = inc.macro_stress_applied.expect("boundary totals and areas give the applied stress");
        for i in 0..d {
            assert!((sig[(i, i)] - applied[(i, i)]).abs() < 1e-6 * applied.norm(), "⟨σ⟩_{i}{i}: {} vs {}", sig[(i, i)], applied[(i, i)]);
            for j in 0..d {
                assert!((sig[(i, j)] - exact[(i, j)]).abs() < 1e-7 * exact.norm(), "⟨σ⟩_{i}{j}: {} vs {}", sig[(i, j)], exact[(i, j)]);
            }
        }
        assert!(inc.applied_load.unwrap() > 0.0);
        assert!(inc.grains.iter().all(|g| g.stress_measured.is_some() && g.stress_reconstructed.is_some()));
    }
}

#[test]
fn run_3d_campaign_recovers_the_true_forces_into_netcdf() {
    let dir = tempfile::tempdir().unwrap();
    let seq = write_campaign(dir.path(), Dim::Three, 150, &loads(Dim::Three, 3), "");
    let o = run(dir.path(), &["run", "campaign.toml", "-o", "results.nc", "--summary", "summary.json"]);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("|<s>rec-applied|/|applied|") && out.contains("results  results.nc"), "{out}");
    let r = read_results(&dir.path().join("results.nc")).unwrap();
    assert_eq!(r.dim, 3);
    check_against_truth(&r, &seq);
    assert!(r.meta.solver_settings.iter().any(|(k, v)| k == "method" && v == "lsq"));
    assert!(r.meta.history.contains("run campaign.toml"));
    // The checkpoints are gone once the output is in place.
    assert!(!dir.path().join("results.nc.parts").exists());
    let js: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("summary.json")).unwrap()).unwrap();
    assert_eq!(js.as_array().unwrap().len(), 3);
    // Off-diagonal terms of Eq. 12 are not zero under non-uniform wall pressures: a few per cent.
    let rel = js[0]["macro_vs_applied"].as_f64().unwrap();
    assert!(rel < 0.05, "{rel}");
}

#[test]
fn run_2d_campaign_recovers_the_true_forces_into_netcdf() {
    let dir = tempfile::tempdir().unwrap();
    let seq = write_campaign(dir.path(), Dim::Two, 120, &loads(Dim::Two, 2), "");
    let o = run(dir.path(), &["run", "campaign.toml", "-o", "out.nc", "--quiet"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(o.stdout.is_empty(), "--quiet prints nothing: {}", text(&o));
    let r = read_results(&dir.path().join("out.nc")).unwrap();
    assert_eq!(r.dim, 2);
    check_against_truth(&r, &seq);
}

#[test]
fn a_broken_increment_is_recorded_and_the_others_finish() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Increment 10 names a missing file; increment 11 has a NaN in its stress table.
    let extra = "\n[[increment]]\nid = 10\ngrains = \"fabric/grains.csv\"\ncontacts = \"fabric/contacts.csv\"\nstress = \"missing/stress.csv\"\n\
                 \n[[increment]]\nid = 11\ngrains = \"fabric/grains.csv\"\ncontacts = \"fabric/contacts.csv\"\nstress = \"bad/stress.csv\"\n";
    let seq = write_campaign(d, Dim::Three, 100, &loads(Dim::Three, 2), extra);
    std::fs::create_dir_all(d.join("bad")).unwrap();
    let good = std::fs::read_to_string(d.join("inc000/stress.csv")).unwrap();
    let mut lines: Vec<String> = good.lines().map(String::from).collect();
    let data_line = lines.iter().position(|l| l.starts_with(|c: char| c.is_ascii_digit())).unwrap() + 3;
    let mut cells: Vec<String> = lines[data_line].split(',').map(String::from).collect();
    cells[2] = "nan".into();
    lines[data_line] = cells.join(",");
    std::fs::write(d.join("bad/stress.csv"), lines.join("\n") + "\n").unwrap();

    let o = run(d, &["run", "campaign.toml", "-o", "results.nc", "--summary", "s.json"]);
    assert_eq!(o.status.code(), Some(1), "something failed: exit 1\n{}", text(&o));
    let all = text(&o);
    assert!(all.contains("2 of 4 increment(s) failed"), "{all}");
    // What a failed increment does not have is —, and null in the summary, not NaN.
    for id in ["10", "11"] {
        let row = all.lines().find(|l| l.split_whitespace().next() == Some(id)).unwrap_or_else(|| panic!("row {id}: {all}"));
        assert!(!row.contains("NaN") && row.contains('—'), "{row}");
    }
    let js: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("s.json")).unwrap()).unwrap();
    assert!(js[0]["macro_vs_applied"].as_f64().is_some_and(|v| (0.0..0.5).contains(&v)), "{}", js[0]);
    assert!(js[2]["macro_vs_applied"].is_null() && js[3]["macro_vs_measured"].is_null(), "{}", js[2]);
    assert!(all.contains("missing/stress.csv"), "the reason names the file: {all}");
    let r = read_results(&d.join("results.nc")).unwrap();
    assert_eq!(r.increment_ids(), vec![0, 1, 10, 11]);
    check_against_truth(&ResultsFile { increments: r.increments[..2].to_vec(), ..r.clone() }, &seq);
    let i10 = r.increment(10).unwrap();
    assert_eq!(i10.status, status::INPUT_ERROR);
    assert!(i10.message.contains("missing/stress.csv") && i10.message.contains("does not exist"), "{}", i10.message);
    let i11 = r.increment(11).unwrap();
    assert_eq!(i11.status, status::INPUT_ERROR);
    // Named with its file and 1-based line.
    assert!(i11.message.contains(&format!("bad/stress.csv:{}", data_line + 1)), "{}", i11.message);
}

#[test]
fn sharded_runs_merged_equal_a_single_run_and_threads_do_not_change_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_campaign(d, Dim::Three, 100, &loads(Dim::Three, 5), "");
    let single = run(d, &["run", "campaign.toml", "-o", "single.nc", "--threads", "1", "-q"]);
    assert!(single.status.success(), "{}", text(&single));
    let two = run(d, &["run", "campaign.toml", "-o", "two.nc", "--threads", "2", "-q"]);
    assert!(two.status.success(), "{}", text(&two));
    for k in 1..=3 {
        let o = run(d, &["run", "campaign.toml", "-o", &format!("part{k}.nc"), "--shard", &format!("{k}/3"), "-q"]);
        assert!(o.status.success(), "{}", text(&o));
    }
    let p1 = read_results(&d.join("part1.nc")).unwrap();
    assert_eq!(p1.increment_ids(), vec![0, 3], "shard 1/3 takes every third increment from the first");
    let o = run(d, &["merge", "part1.nc", "part2.nc", "part3.nc", "-o", "merged.nc"]);
    assert!(o.status.success(), "{}", text(&o));
    let a = read_results(&d.join("single.nc")).unwrap();
    let b = read_results(&d.join("two.nc")).unwrap();
    let m = read_results(&d.join("merged.nc")).unwrap();
    assert!(a.same_data(&b), "--threads 1 and --threads 2 give the same file");
    assert!(a.same_data(&m), "shards merged give the single run's file");
    assert!(m.meta.history.contains("--shard 2/3") && m.meta.history.contains("merge part1.nc"), "{}", m.meta.history);
    // A subset by id: the manifest's range syntax (both ends included, as issue 4's "3..10").
    let o = run(d, &["run", "campaign.toml", "-o", "sub.nc", "--increments", "1..2", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(read_results(&d.join("sub.nc")).unwrap().increment_ids(), vec![1, 2]);
    // Bad selections and shards are usage errors.
    for args in [&["--increments", "42"][..], &["--shard", "0/3"][..], &["--shard", "4/3"][..], &["--increments", "7..9"][..]] {
        let o = run(d, &[&["run", "campaign.toml", "-o", "x.nc"][..], args].concat());
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
        assert!(!d.join("x.nc").exists());
    }
}

fn checkpoints(dir: &Path) -> usize {
    std::fs::read_dir(dir).map(|rd| rd.filter_map(Result::ok).filter(|e| e.path().extension().is_some_and(|x| x == "nc")).count()).unwrap_or(0)
}

/// Polls until `dir` holds more than `n` `.nc` checkpoints.
fn wait_for_checkpoint(dir: &Path, n: usize, child: &mut std::process::Child) -> bool {
    for _ in 0..20_000 {
        if checkpoints(dir) > n {
            return true;
        }
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    false
}

#[test]
fn a_killed_run_leaves_no_results_file_and_resume_completes_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Many increments on the same files, one thread: the run takes a while.
    let extra = "\n[[increments]]\nids = \"100..=199\"\ngrains = \"fabric/grains.csv\"\ncontacts = \"fabric/contacts.csv\"\nstress = \"inc{id:03}/stress.csv\"\n";
    write_campaign(d, Dim::Three, 80, &loads(Dim::Three, 1), extra);
    for id in 100..=199 {
        std::fs::create_dir_all(d.join(format!("inc{id:03}"))).unwrap();
        std::fs::copy(d.join("inc000/stress.csv"), d.join(format!("inc{id:03}/stress.csv"))).unwrap();
    }
    let parts: PathBuf = d.join("results.nc.parts");
    // Killed twice at different points (the second time while resuming), each time after a few
    // more increments are done.
    let mut done = 0;
    for (round, wait) in [(0, 1), (1, 3)] {
        let mut args = vec!["run", "campaign.toml", "-o", "results.nc", "--threads", "1", "-q"];
        if round > 0 {
            args.push("--resume");
        }
        let mut child = bin().current_dir(d).args(&args).spawn().unwrap();
        assert!(wait_for_checkpoint(&parts, done + wait - 1, &mut child), "round {round}: the run wrote a checkpoint before finishing");
        child.kill().unwrap(); // SIGKILL: no chance to clean up
        child.wait().unwrap();
        assert!(!d.join("results.nc").exists(), "a killed run leaves no results file");
        let now = checkpoints(&parts);
        assert!(now >= done + wait && now < 101, "round {round}: {now} checkpoints after {done}");
        done = now;
    }
    // One checkpoint damaged on disk (cut to half its size): not used, its increment computed
    // again, with a warning naming it.
    let damaged = std::fs::read_dir(&parts)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "nc"))
        .min()
        .unwrap();
    let bytes = std::fs::read(&damaged).unwrap();
    std::fs::write(&damaged, &bytes[..bytes.len() / 2]).unwrap();
    let o = run(d, &["run", "campaign.toml", "-o", "results.nc", "--resume", "--summary", "s.json"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("(resumed)"), "{}", text(&o));
    let name = damaged.file_name().unwrap().to_str().unwrap();
    let id = name.trim_start_matches("increment_").trim_end_matches(".nc");
    let warning = format!("warning: checkpoint not used, increment {id} is computed again: results.nc.parts/{name}: ");
    assert!(text(&o).contains(&warning), "{}", text(&o));
    let js: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("s.json")).unwrap()).unwrap();
    let reused = js.as_array().unwrap().iter().filter(|r| r["reused"] == true).count();
    assert_eq!(reused, done - 1, "every complete checkpoint but the damaged one is reused");
    let resumed = read_results(&d.join("results.nc")).unwrap();
    assert_eq!(resumed.increments.len(), 101);
    assert!(!parts.exists());
    let o = run(d, &["run", "campaign.toml", "-o", "fresh.nc", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let fresh = read_results(&d.join("fresh.nc")).unwrap();
    assert!(resumed.same_data(&fresh), "resume gives what an uninterrupted run gives");

    // Resuming with other solver settings is refused, naming the file.
    let o = run(d, &["run", "campaign.toml", "-o", "results.nc", "--resume", "--method", "equilibrium", "-q"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("results.nc: cannot resume"), "{}", text(&o));

    // A damaged output is not replaced by --resume: the user's file, refused with exit 2.
    let bytes = std::fs::read(d.join("fresh.nc")).unwrap();
    std::fs::write(d.join("fresh.nc"), &bytes[..bytes.len() / 2]).unwrap();
    let o = run(d, &["run", "campaign.toml", "-o", "fresh.nc", "--resume", "-q"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("fresh.nc") && text(&o).contains("--resume cannot reuse it"), "{}", text(&o));
    assert_eq!(std::fs::read(d.join("fresh.nc")).unwrap().len(), bytes.len() / 2, "left as it was");
}

/// The ids `--summary` lists as reused.
fn reused_ids(summary: &Path) -> Vec<i64> {
    let js: serde_json::Value = serde_json::from_slice(&std::fs::read(summary).unwrap()).unwrap();
    js.as_array().unwrap().iter().filter(|r| r["reused"] == true).map(|r| r["id"].as_i64().unwrap()).collect()
}

#[test]
fn resume_computes_again_exactly_the_increments_whose_inputs_changed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_campaign(d, Dim::Three, 80, &loads(Dim::Three, 3), "");
    let resume = |d: &Path| run(d, &["run", "campaign.toml", "-o", "results.nc", "--resume", "-q", "--summary", "s.json"]);
    let o = run(d, &["run", "campaign.toml", "-o", "results.nc", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let first = read_results(&d.join("results.nc")).unwrap();
    assert!(first.increments.iter().all(|r| r.input_digest.starts_with("grainforce-input-1 settings:")), "every increment records its inputs");
    let digests: Vec<&str> = first.increments.iter().map(|r| r.input_digest.as_str()).collect();
    assert_ne!(digests[0], digests[1], "increments with other stress files and loads differ");

    // Nothing changed: everything reused, silently.
    let o = resume(d);
    assert!(o.status.success() && !text(&o).contains("warning"), "{}", text(&o));
    assert_eq!(reused_ids(&d.join("s.json")), vec![0, 1, 2]);

    // Increment 1's stress file re-processed, and a comment added to the manifest: only 1 is
    // computed again, with a warning naming what changed, and the file is what a fresh run gives.
    std::fs::copy(d.join("inc002/stress.csv"), d.join("inc001/stress.csv")).unwrap();
    let mut m = std::fs::read_to_string(d.join("campaign.toml")).unwrap();
    m.insert_str(0, "# re-processed increment 1\n");
    std::fs::write(d.join("campaign.toml"), &m).unwrap();
    let o = resume(d);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("warning: increment 1 of results.nc: computed again: its stress or strain input changed since it was computed"), "{}", text(&o));
    assert_eq!(text(&o).matches("computed again").count(), 1, "{}", text(&o));
    assert_eq!(reused_ids(&d.join("s.json")), vec![0, 2]);
    let resumed = read_results(&d.join("results.nc")).unwrap();
    assert!(!resumed.same_data(&first), "increment 1 has new forces");
    let o = run(d, &["run", "campaign.toml", "-o", "fresh.nc", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(resumed.same_data(&read_results(&d.join("fresh.nc")).unwrap()), "resume gives what a fresh run on the new inputs gives");

    // The campaign moved to another directory: contents, not paths, are compared.
    let moved = tempfile::tempdir().unwrap();
    let e = moved.path();
    for sub in ["fabric", "inc000", "inc001", "inc002"] {
        std::fs::create_dir_all(e.join(sub)).unwrap();
        for f in std::fs::read_dir(d.join(sub)).unwrap() {
            let f = f.unwrap().path();
            std::fs::copy(&f, e.join(sub).join(f.file_name().unwrap())).unwrap();
        }
    }
    for f in ["campaign.toml", "results.nc"] {
        std::fs::copy(d.join(f), e.join(f)).unwrap();
    }
    let o = resume(e);
    assert!(o.status.success() && !text(&o).contains("warning"), "{}", text(&o));
    assert_eq!(reused_ids(&e.join("s.json")), vec![0, 1, 2]);

    // A campaign-wide setting changed (a platen's area): every increment computed again.
    let line = m.lines().find(|l| l.starts_with("area = ")).unwrap().to_string();
    let area: f64 = line["area = ".len()..].parse().unwrap();
    std::fs::write(d.join("campaign.toml"), m.replacen(&line, &format!("area = {:?}", area * 1.01), 1)).unwrap();
    let o = resume(d);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("warning: increments 0–2 of results.nc: computed again: the manifest's campaign-wide settings"), "{}", text(&o));
    assert_eq!(text(&o).matches("computed again").count(), 1, "one line for the three: {}", text(&o));
    assert_eq!(reused_ids(&d.join("s.json")), Vec::<i64>::new());

    // An input that cannot be read any more (archived): its result is kept, with a warning.
    std::fs::remove_file(d.join("inc002/stress.csv")).unwrap();
    let o = resume(d);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("warning: increment 2 kept from results.nc, unchecked: inc002/stress.csv: cannot read it to check it for changes"), "{}", text(&o));
    assert_eq!(reused_ids(&d.join("s.json")), vec![0, 1, 2]);
}

#[test]
fn a_full_disk_gives_an_error_and_leaves_no_partial_results_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_campaign(d, Dim::Three, 150, &loads(Dim::Three, 2), "");
    // A file-size limit (RLIMIT_FSIZE, 64 blocks) stands in for a full disk: writes beyond it fail
    // with EFBIG (SIGXFSZ is ignored, so the write returns the error instead of killing us).
    let cmd = format!("trap '' XFSZ; ulimit -f 64; exec '{}' run campaign.toml -o results.nc -q", env!("CARGO_BIN_EXE_grainforce"));
    let o = Command::new("sh").current_dir(d).args(["-c", &cmd]).output().unwrap();
    assert!(!o.status.success(), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("error:") && err.contains(".nc"), "the error names the file: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!d.join("results.nc").exists(), "no results file");
    let leftovers: Vec<_> = walk(d).into_iter().filter(|p| p.to_string_lossy().ends_with(".tmp")).collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

fn walk(d: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(d).unwrap().filter_map(Result::ok) {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn flag_outliers_and_force_std_reach_the_results_file() {
    use grainforce::synth::{CorruptCount, Corruption, CorruptionMode, Noise, NoiseStd};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let p = SynthParams {
        dim: Dim::Two,
        n_grains: 200,
        seed: 3,
        admissibility: Admissibility::EquilibriumOnly,
        relax_iterations: 1500,
        noise: Some(Noise { std: NoiseStd::Relative(1e-3) }),
        corrupt: Some(Corruption { grains: CorruptCount::Count(3), mode: CorruptionMode::Scale { factor: 1.5 } }),
        ..SynthParams::default()
    };
    let seq = write_campaign_with(d, p, &loads(Dim::Two, 1), "");
    let o = run(d, &["run", "campaign.toml", "-o", "r.nc", "--flag-outliers", "--force-std", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let r = read_results(&d.join("r.nc")).unwrap();
    let inc = &r.increments[0];
    let bad: Vec<i64> = seq[0].corrupted.iter().map(|&g| seq[0].fabric.grains[g].id.0).collect();
    let flagged: Vec<i64> = inc.grains.iter().filter(|g| g.flagged == Some(true)).map(|g| g.id).collect();
    for b in &bad {
        assert!(flagged.contains(b), "corrupted grain {b} flagged: {flagged:?}");
    }
    assert!(flagged.len() <= bad.len() + 2, "few false flags: {flagged:?} (bad {bad:?})");
    assert_eq!(inc.n_flagged as usize, flagged.len());
    assert!(r.meta.flag_rule.starts_with("chi2 >"), "{}", r.meta.flag_rule);
    assert!(inc.grains.iter().all(|g| g.flagged.is_some()), "every grain assessed");
    // Standard deviations of every force, positive; the chi-square of each grain written.
    // (a smooth wall carries only its normal component, so one component may be exactly 0).
    assert!(inc.contacts.iter().all(|c| c.force_std.is_some_and(|s| s.norm() > 0.0 && s.x >= 0.0 && s.y >= 0.0)));
    assert!(inc.grains.iter().filter(|g| g.stress_measured.is_some()).all(|g| g.extra.get("grain_chi2").is_some_and(|v| v.is_finite() && *v >= 0.0)));
    assert!(inc.extra.get("coordination_number").is_some_and(|z| *z > 2.0 && *z < 6.0), "{:?}", inc.extra.get("coordination_number"));
    // Every grain states its std: κ = 1, and the robust estimate over the unflagged grains is
    // near 1 (the stds are the generator's).
    assert_eq!(inc.extra.get("noise_scale"), Some(&1.0));
    let k = inc.extra.get("noise_scale_estimate").copied().unwrap_or(f64::NAN);
    assert!(k > 0.7 && k < 1.4, "noise_scale_estimate {k}");
    // Without the corruption the flagged grains' forces would be near the truth: the re-solved
    // network is within a few per cent of it.
    let truth = truth_by_key(&seq[0]);
    let (mut num, mut den) = (0.0, 0.0);
    for c in &inc.contacts {
        num += (c.force.unwrap() - truth[&c.key]).norm_squared();
        den += truth[&c.key].norm_squared();
    }
    assert!((num / den).sqrt() < 0.1, "force error after the re-solve {}", (num / den).sqrt());
    // The relative differences of the macroscopic stresses, as `report` computes them (2D: the
    // in-plane block).
    let diffs = grainforce::diagnostics::macro_differences(&inc.macro_stress_measured, &inc.macro_stress_reconstructed, inc.macro_stress_applied.as_ref(), 2);
    for (name, want) in ["macro_difference_reconstructed_measured", "macro_difference_reconstructed_applied", "macro_difference_measured_applied"].iter().zip(diffs) {
        let want = want.expect("all three stresses known");
        assert!(want > 0.0 && want < 0.2, "{name} = {want}");
        assert_eq!(inc.extra.get(*name), Some(&want), "{name}");
    }

    // The specimen volume is the generator's box (2D: area × thickness), and Eq. 11 recomputed
    // from the file alone (grain volumes, measured stresses, V) gives macro_stress_measured.
    let v = inc.extra.get("specimen_volume").copied().expect("specimen_volume written");
    assert!((v - seq[0].volume).abs() <= 1e-12 * seq[0].volume, "V = {v}, box {}", seq[0].volume);
    let mut sum = grainforce::tensor::Mat3::zeros();
    for g in inc.grains.iter().filter(|g| g.stress_measured.is_some()) {
        sum += g.stress_measured.unwrap() * g.volume;
    }
    let eq11 = sum / v;
    assert!((eq11 - inc.macro_stress_measured).norm() <= 1e-9 * inc.macro_stress_measured.norm(), "{eq11} against {}", inc.macro_stress_measured);

    // The same from the manifest's [diagnostics] keys, without the options.
    let mut toml = std::fs::read_to_string(d.join("campaign.toml")).unwrap();
    toml += "\n[diagnostics]\nflag_outliers = true\nforce_std = true\n";
    std::fs::write(d.join("campaign.toml"), toml).unwrap();
    let o = run(d, &["run", "campaign.toml", "-o", "m.nc", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let m = read_results(&d.join("m.nc")).unwrap();
    let mi = &m.increments[0];
    assert_eq!(mi.n_flagged, inc.n_flagged);
    for (a, b) in mi.contacts.iter().zip(&inc.contacts) {
        assert_eq!(a.force_std, b.force_std, "contact_force_std from [diagnostics] force_std = true");
    }
}

#[test]
fn a_fit_too_large_for_the_memory_budget_leaves_the_forces_and_says_why() {
    // The fit (misfits, flags, force std) needs a sparse Cholesky factor that the solve does
    // not; where it would not fit (here a budget of 64 KiB), the increment keeps its forces,
    // status ok, and its message names the sizes and what to do.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = write_campaign(d, Dim::Two, 200, &loads(Dim::Two, 2), "");
    let o = bin().current_dir(d).env("GRAINFORCE_MEMORY_BUDGET", "64K").args(["run", "campaign.toml", "-o", "r.nc", "--flag-outliers", "--force-std"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("GRAINFORCE_MEMORY_BUDGET=64K"), "the run's summary repeats the message: {}", text(&o));
    // Its table has no flag count for increments that were not assessed (not a 0).
    let summary = text(&o);
    let rows: Vec<&str> = summary.lines().filter(|l| l.trim_start().starts_with(|c: char| c.is_ascii_digit()) && l.contains(" ok ")).collect();
    assert!(!rows.is_empty() && rows.iter().all(|l| l.trim_end().ends_with('—')), "{rows:?}");
    let r = read_results(&d.join("r.nc")).unwrap();
    let truth = truth_by_key(&seq[0]);
    for inc in &r.increments {
        assert_eq!(inc.status, status::OK, "{}", inc.message);
        assert!(inc.message.contains("no misfit statistics, flags or force std") && inc.message.contains("KiB") && inc.message.contains("without --flag-outliers"), "{}", inc.message);
        assert!(inc.grains.iter().all(|g| g.flagged.is_none() && !g.extra.contains_key("grain_chi2")), "no fit written");
        assert!(!inc.extra.contains_key("noise_scale") && !inc.extra.contains_key("noise_scale_estimate"), "{:?}", inc.extra);
        assert!(inc.contacts.iter().all(|c| c.force.is_some() && c.force_std.is_none()));
    }
    // Exact stresses: least squares recovers the true forces of the first increment.
    let (mut num, mut den) = (0.0, 0.0);
    for c in &r.increments[0].contacts {
        num += (c.force.unwrap() - truth[&c.key]).norm_squared();
        den += truth[&c.key].norm_squared();
    }
    assert!((num / den).sqrt() < 1e-6, "force error {}", (num / den).sqrt());
    // With the budget lifted the same run has its fit.
    let o = bin().current_dir(d).env("GRAINFORCE_MEMORY_BUDGET", "8G").args(["run", "campaign.toml", "-o", "r2.nc", "--flag-outliers", "-q"]).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let r = read_results(&d.join("r2.nc")).unwrap();
    assert!(r.increments.iter().all(|i| i.message.is_empty() || !i.message.contains("no misfit")), "{:?}", r.increments[0].message);
    assert!(r.increments.iter().all(|i| i.grains.iter().all(|g| g.flagged.is_some())));
}

#[test]
fn demo_runs_end_to_end_on_a_small_campaign() {
    let dir = tempfile::tempdir().unwrap();
    let o = run(dir.path(), &["demo", "small", "--grains", "150", "--increments", "2"]);
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("force error (rms, relative)") && out.contains("The mis-measured grains"), "{out}");
    let d = dir.path().join("small");
    for f in ["campaign.toml", "fabric/grains.csv", "fabric/contacts.csv", "inc000/grains.out", "inc001/forces_true.csv", "results.nc"] {
        assert!(d.join(f).is_file(), "{f}");
    }
    let r = read_results(&d.join("results.nc")).unwrap();
    assert_eq!(r.increment_ids(), vec![0, 1]);
    assert!(r.increments.iter().all(|i| i.status == status::OK && i.applied_load.is_some()), "{:?}", r.increments.iter().map(|i| &i.message).collect::<Vec<_>>());
    // The demo flags: of its three corrupted grains (listed at the end of its output), the
    // strain ×3 and the 90° rotation are flagged in every increment, with at most one false flag.
    // (The third, a dilatation of 1e-3, is an isotropic stress error that the grain's own contacts
    // can carry; it is not always detectable.)
    let bad: Vec<(i64, String)> = out.lines().filter_map(|l| {
        let (id, what) = l.trim().strip_prefix("grain ")?.split_once(':')?;
        Some((id.parse().ok()?, what.to_string()))
    }).collect();
    assert_eq!(bad.len(), 3, "{out}");
    for inc in &r.increments {
        let flagged: Vec<i64> = inc.grains.iter().filter(|g| g.flagged == Some(true)).map(|g| g.id).collect();
        for (id, what) in &bad {
            if what.contains("multiplied") || what.contains("rotated") {
                assert!(flagged.contains(id), "increment {}: {id} ({what}) not flagged: {flagged:?}\n{out}", inc.id);
            }
        }
        let false_flags = flagged.iter().filter(|g| !bad.iter().any(|(b, _)| b == *g)).count();
        assert!(false_flags <= 1, "increment {}: flagged {flagged:?}, corrupted {bad:?}", inc.id);
    }
    // The demo's manifest is an ordinary campaign: `check` accepts it.
    let o = run(&d, &["check", "campaign.toml"]);
    assert!(o.status.code() != Some(2), "{}", text(&o));
}

/// The records of every increment of `dir/campaign.toml`, computed one by one and written at
/// once: what a run's output must hold whichever way it is written.
fn records_written_at_once(dir: &Path) -> ResultsFile {
    use grainforce::campaign::manifest::Manifest;
    use grainforce::campaign::run::{process_increment, results_meta, RunOptions, Settings};
    let m = Manifest::read(&dir.join("campaign.toml")).unwrap();
    let settings = Settings::of(&m, &RunOptions::default());
    let recs = m.increments.iter().map(|spec| process_increment(&m, spec, &settings)).collect();
    ResultsFile::from_increments(results_meta(&m, &settings, "test"), m.dim.n(), recs).unwrap()
}

#[test]
fn the_output_written_during_the_run_holds_what_the_records_written_at_once_hold() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Increment 10 fails (its stress table is missing) on the shared fabric: the output is
    // written during the run. Both threads counts give it.
    let extra = "\n[[increment]]\nid = 10\ngrains = \"fabric/grains.csv\"\ncontacts = \"fabric/contacts.csv\"\nstress = \"missing/stress.csv\"\n";
    write_campaign(d, Dim::Three, 100, &loads(Dim::Three, 3), extra);
    let expected = records_written_at_once(d);
    assert_eq!(expected.increment_ids(), vec![0, 1, 2, 10]);
    // The manifest named as the records' was read (messages name the files by it).
    let manifest = d.join("campaign.toml");
    let manifest = manifest.to_str().unwrap();
    for threads in ["1", "2"] {
        let o = run(d, &["run", manifest, "-o", "live.nc", "--threads", threads, "-q"]);
        assert_eq!(o.status.code(), Some(1), "{}", text(&o));
        let got = read_results(&d.join("live.nc")).unwrap();
        for (a, b) in got.increments.iter().zip(&expected.increments) {
            assert_eq!(a.message, b.message, "increment {}", a.id);
        }
        assert!(got.same_data(&expected), "--threads {threads}: the output differs from the records written at once");
        assert!(!d.join("live.nc.parts").exists());
    }

    // Increment 11 fails on a fabric of its own that has a grain no other has: the union the
    // output was laid out for is not the increments' (grain 99999 is in no record), so the
    // output is written from the checkpoints at the end, and still holds the same.
    let mut grains = std::fs::read_to_string(d.join("fabric/grains.csv")).unwrap();
    grains += "99999,0.0,0.0,0.0,1e-12\n";
    std::fs::create_dir_all(d.join("fabric2")).unwrap();
    std::fs::write(d.join("fabric2/grains.csv"), grains).unwrap();
    let mut toml = std::fs::read_to_string(d.join("campaign.toml")).unwrap();
    toml += "\n[[increment]]\nid = 11\ngrains = \"fabric2/grains.csv\"\ncontacts = \"fabric/contacts.csv\"\nstress = \"missing/stress.csv\"\n";
    std::fs::write(d.join("campaign.toml"), toml).unwrap();
    let expected = records_written_at_once(d);
    assert!(!expected.grain_ids.contains(&99999));
    let o = run(d, &["run", manifest, "-o", "late.nc", "--threads", "2", "-q"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let got = read_results(&d.join("late.nc")).unwrap();
    assert_eq!(got.increment_ids(), vec![0, 1, 2, 10, 11]);
    assert!(got.same_data(&expected), "the output written at the end differs from the records written at once");
    let leftovers: Vec<_> = walk(d).into_iter().filter(|p| p.to_string_lossy().ends_with(".tmp")).collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

#[test]
fn an_output_in_a_missing_directory_is_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_campaign(d, Dim::Two, 40, &loads(Dim::Two, 1), "");
    std::fs::write(d.join("a_file"), "").unwrap();
    for (args, parent) in [
        (vec!["run", "campaign.toml", "-o", "missing/results.nc"], "missing"),
        (vec!["run", "campaign.toml", "-o", "a_file/results.nc"], "a_file"),
        (vec!["run", "campaign.toml", "-o", "r.nc", "--summary", "missing/s.json"], "missing"),
        (vec!["merge", "p1.nc", "p2.nc", "-o", "missing/merged.nc"], "missing"),
        (vec!["stress", "grains.out", "--format", "hexrd", "--material", "m.toml", "-o", "missing/stress.csv"], "missing"),
    ] {
        let o = run(d, &args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", text(&o));
        let why = if parent == "a_file" { "is not a directory" } else { "does not exist" };
        let flag = args[args.len() - 2];
        assert!(text(&o).contains(&format!("error: {parent}: the directory of the output ({flag} {}) {why}", args[args.len() - 1])), "{args:?}: {}", text(&o));
    }
    assert!(!d.join("missing").exists() && !d.join("r.nc").exists(), "nothing computed");
}

#[test]
fn resuming_an_output_keeps_its_history() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_campaign(d, Dim::Two, 40, &loads(Dim::Two, 2), "");
    let o = run(d, &["run", "campaign.toml", "-o", "r.nc", "--increments", "0", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = run(d, &["run", "campaign.toml", "-o", "r.nc", "--resume", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let r = read_results(&d.join("r.nc")).unwrap();
    assert_eq!(r.increment_ids(), vec![0, 1]);
    let lines: Vec<&str> = r.meta.history.lines().collect();
    assert_eq!(lines.len(), 2, "{}", r.meta.history);
    assert!(lines[0].ends_with("--increments 0 -q") && lines[1].ends_with("--resume -q"), "{}", r.meta.history);
}

#[test]
fn a_campaign_refuses_a_second_contact_of_a_pair_and_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_campaign(d, Dim::Two, 40, &loads(Dim::Two, 1), "");
    // A second fabric, its first grain–grain contact repeated the other way round.
    let table = std::fs::read_to_string(d.join("fabric/contacts.csv")).unwrap();
    let mut lines: Vec<String> = table.lines().map(String::from).collect();
    let at = lines.iter().position(|l| l.split(',').nth(2).is_some_and(|b| b.parse::<i64>().is_ok())).unwrap();
    let f: Vec<&str> = lines[at].split(',').collect();
    let mut twin: Vec<String> = f.iter().map(|s| s.to_string()).collect();
    twin[0] = "99999".into();
    twin.swap(1, 2);
    lines.push(twin.join(","));
    std::fs::write(d.join("fabric/twice.csv"), lines.join("\n") + "\n").unwrap();
    let toml = std::fs::read_to_string(d.join("campaign.toml")).unwrap();
    let extra = "\n[[increment]]\nid = 5\ngrains = \"fabric/grains.csv\"\ncontacts = \"fabric/twice.csv\"\nstress = \"inc000/stress.csv\"\n";
    std::fs::write(d.join("campaign.toml"), toml + extra).unwrap();
    let o = run(d, &["run", "campaign.toml", "-o", "r.nc"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let r = read_results(&d.join("r.nc")).unwrap();
    assert_eq!(r.increment(0).unwrap().status, status::OK);
    let i5 = r.increment(5).unwrap();
    assert_eq!(i5.status, status::INPUT_ERROR);
    assert!(i5.message.contains("twice.csv") && i5.message.contains("join the same pair") && i5.message.contains("contact 99999"), "{}", i5.message);
    // …on the line of the second contact of the pair (the table's last).
    assert!(i5.message.contains(&format!("twice.csv:{}:", lines.len())), "{}", i5.message);
}

/// What was not assessed is not reported as assessed: a grain without a measured stress has
/// `grain_flagged` fill (not 0); without flagging `n_flagged` is −1 (not 0); an increment with
/// fewer equations than unknowns (no stress rows at all) is `rank_deficient` with its counts.
#[test]
fn unassessed_grains_and_an_underdetermined_increment_are_recorded_as_such() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = write_campaign(d, Dim::Two, 200, &loads(Dim::Two, 2), "");
    // Increment 0 loses the stress row of one grain, increment 1 every row.
    let s0 = d.join("inc000/stress.csv");
    let text0 = std::fs::read_to_string(&s0).unwrap();
    let mut lines: Vec<&str> = text0.lines().collect();
    let header = lines.iter().position(|l| l.starts_with("grain,")).unwrap();
    let dropped: i64 = lines[header + 1].split(',').next().unwrap().parse().unwrap();
    lines.remove(header + 1);
    std::fs::write(&s0, lines.join("\n") + "\n").unwrap();
    let s1 = d.join("inc001/stress.csv");
    let text1 = std::fs::read_to_string(&s1).unwrap();
    std::fs::write(&s1, text1.lines().take_while(|l| !l.starts_with("grain,")).chain(["grain,sxx,syy,sxy"]).collect::<Vec<_>>().join("\n") + "\n").unwrap();

    let o = run(d, &["run", "campaign.toml", "-o", "f.nc", "--flag-outliers", "-q"]);
    assert_eq!(o.status.code(), Some(1), "increment 1 fails: {}", text(&o));
    let r = read_results(&d.join("f.nc")).unwrap();
    let (i0, i1) = (&r.increments[0], &r.increments[1]);
    assert_eq!(i0.status, status::OK, "{}", i0.message);
    for g in &i0.grains {
        assert_eq!(g.flagged.is_none(), g.id == dropped, "grain {}: flagged {:?}", g.id, g.flagged);
    }
    assert!(i0.n_flagged >= 0);
    assert_eq!(i1.status, status::RANK_DEFICIENT, "{}", i1.message);
    assert!(i1.message.contains("unknowns but only"), "{}", i1.message);
    let contacts = seq[1].fabric.contacts.len() as i64;
    assert!(i1.n_unknowns > i1.n_equations && i1.n_equations > 0 && i1.n_unknowns <= 2 * contacts, "{} unknowns, {} equations", i1.n_unknowns, i1.n_equations);
    assert_eq!((i1.n_grains, i1.n_contacts), (200, contacts));
    assert_eq!(i1.n_flagged, -1);

    let o = run(d, &["run", "campaign.toml", "-o", "n.nc", "--increments", "0", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let r = read_results(&d.join("n.nc")).unwrap();
    assert_eq!(r.increments[0].n_flagged, -1, "no flagging asked for: none assessed");
    assert!(r.increments[0].grains.iter().all(|g| g.flagged.is_none()));
}

/// Issue 7's exit codes: a run in which not one increment can read its inputs (here the shared
/// contacts table is missing) could not start: exit 2, the reason named, each increment recorded.
#[test]
fn a_run_where_no_increment_can_read_its_inputs_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_campaign(d, Dim::Two, 100, &loads(Dim::Two, 2), "");
    std::fs::remove_file(d.join("fabric/contacts.csv")).unwrap();
    let o = run(d, &["run", "campaign.toml", "-o", "x.nc", "-q"]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(t.contains("no increment could start") && t.contains("grainforce check campaign.toml"), "{t}");
    let r = read_results(&d.join("x.nc")).unwrap();
    assert!(r.increments.iter().all(|i| i.status == status::INPUT_ERROR && i.message.contains("contacts.csv")));
}

/// The demo's strain noise (1e-4 on each tensor strain component, stated as `strain_std`) gives
/// calibrated force standard deviations: the fraction of true force components within ±2σ is in
/// issue 6's 0.9–0.99, and the robust noise scale of the good grains is about 1. (With the stress
/// std taken as ‖C‖ std_ε, a bound, the coverage was 0.991 and the noise scale 0.75.)
#[test]
fn strain_based_force_stds_are_calibrated() {
    let dir = tempfile::tempdir().unwrap();
    let o = run(dir.path(), &["demo", "cal", "--grains", "400", "--increments", "2", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let d = dir.path().join("cal");
    let o = run(&d, &["run", "campaign.toml", "--force-std", "-o", "fs.nc", "-q"]);
    assert!(o.status.success(), "{}", text(&o));
    let r = read_results(&d.join("fs.nc")).unwrap();
    let (mut inside, mut n) = (0usize, 0usize);
    for inc in &r.increments {
        let k = inc.extra.get("noise_scale_estimate").copied().unwrap_or(f64::NAN);
        assert!(k > 0.85 && k < 1.15, "increment {}: noise_scale_estimate {k}", inc.id);
        let t = tables::Table::read(&d.join(format!("inc{:03}/forces_true.csv", inc.id)), &["contact", "grain_a", "grain_b", "fx", "fy", "fz", "fn", "ft"], &[]).unwrap();
        let mut truth = HashMap::new();
        for row in t.rows() {
            let a = row.i64("grain_a").unwrap();
            let f = Vec3::new(row.f64("fx").unwrap(), row.f64("fy").unwrap(), row.f64("fz").unwrap());
            match row.text("grain_b").parse::<i64>() {
                Ok(b) => {
                    truth.insert(ContactKey::grains(a, b), f);
                    truth.insert(ContactKey::grains(b, a), -f);
                }
                Err(_) => {
                    truth.insert(ContactKey { grain_a: a, grain_b: None, boundary: Some(row.text("grain_b").to_string()) }, f);
                }
            }
        }
        for c in &inc.contacts {
            let (Some(f), Some(s), Some(t)) = (c.force, c.force_std, truth.get(&c.key)) else { continue };
            for k in 0..3 {
                if s[k] > 0.0 {
                    n += 1;
                    inside += usize::from((f[k] - t[k]).abs() <= 2.0 * s[k]);
                }
            }
        }
    }
    let cov = inside as f64 / n as f64;
    assert!(n > 3000 && (0.9..=0.99).contains(&cov), "±2σ coverage {cov} over {n} force components");
}
