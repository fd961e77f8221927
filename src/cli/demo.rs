//! `grainforce demo`: writes the bundled synthetic campaign (HEXRD strain files, CT fabric tables,
//! manifest; [`crate::campaign::demo`]), runs it like `grainforce run`, and shows how well the
//! forces are recovered and which grains were flagged.

use std::time::Instant;

use super::{command_line, CliError, DemoArgs, EXIT_FAILED, EXIT_OK};
use crate::campaign::demo::{write_demo, DemoParams};
use crate::campaign::manifest::Manifest;
use crate::campaign::run::{run_campaign, NoProgress, RunOptions};
use crate::output::netcdf::read_results;

pub(super) fn run(a: DemoArgs) -> Result<i32, CliError> {
    let t0 = Instant::now();
    let dir = a.dir.clone().unwrap_or_else(|| std::path::PathBuf::from("grainforce-demo"));
    let p = DemoParams { grains: a.grains, increments: a.increments, seed: a.seed, strain_noise: a.strain_noise, ..DemoParams::default() };
    if !(p.strain_noise.is_finite() && p.strain_noise >= 0.0) {
        return Err(CliError::usage(anyhow::anyhow!("--strain-noise {}: must be ≥ 0", p.strain_noise)));
    }
    if p.grains < 20 || p.increments == 0 {
        return Err(CliError::usage(anyhow::anyhow!("the demo needs at least 20 grains and 1 increment")));
    }
    if !a.quiet {
        println!(
            "grainforce demo: {} grains of quartz sand, {} load increments (axial {:.0} → {:.0} MPa at {:.0} MPa confinement),\n\
             HEXRD strain files with strain noise {:.0e} and 3 mis-measured grains → {}/",
            p.grains,
            p.increments,
            p.axial.0 / 1e6,
            p.axial.1 / 1e6,
            p.confining / 1e6,
            p.strain_noise,
            dir.display()
        );
    }
    let truth = write_demo(&dir, &p).map_err(CliError::failed)?;
    let t_gen = t0.elapsed().as_secs_f64();
    let m = Manifest::read(&truth.manifest).map_err(CliError::failed)?;
    let output = dir.join("results.nc");
    let opts = RunOptions { history: command_line(), ..RunOptions::default() };
    let report = run_campaign(&m, &opts, &output, &NoProgress).map_err(CliError::failed)?;
    let results = read_results(&output).map_err(CliError::failed)?;
    if !a.quiet {
        println!("\ngrainforce run {} -o {}\n", truth.manifest.display(), output.display());
        print!("{}", report.table());
        println!("\nAgainst the truth (forces_true.csv):");
        println!("  inc  axial load [N]  force error (rms, relative)  corr(fn)  flagged grains (* = truly mis-measured)");
        if m.diagnostics.flag_outliers {
            println!("       (flagging by the manifest's [diagnostics] rule)");
        }
        for inc in &results.increments {
            let Some(tf) = truth.forces.get(inc.id as usize) else { continue };
            let (mut num, mut den) = (0.0, 0.0);
            let mut pairs = Vec::new();
            for c in &inc.contacts {
                if let (Some(f), Some(t)) = (c.force, tf.get(&c.key)) {
                    num += (f - t).norm_squared();
                    den += t.norm_squared();
                    if let Some(n) = c.normal {
                        pairs.push((-f.dot(&n), -t.dot(&n)));
                    }
                }
            }
            let star = |id: i64| if truth.corrupted.iter().any(|(c, _)| *c == id) { "*" } else { "" };
            let mut flagged: Vec<String> = inc.grains.iter().filter(|g| g.flagged == Some(true)).map(|g| format!("{}{}", g.id, star(g.id))).collect();
            if inc.grains.iter().all(|g| g.flagged.is_none()) {
                // Flagging is off: the five largest misfits instead.
                let mut by: Vec<_> = inc.grains.iter().filter(|g| g.misfit.is_some_and(f64::is_finite)).collect();
                by.sort_by(|a, b| b.misfit.unwrap().total_cmp(&a.misfit.unwrap()));
                flagged = by.iter().take(5).map(|g| format!("{}{} ({:.1})", g.id, star(g.id), g.misfit.unwrap())).collect();
                flagged.insert(0, "largest misfit:".into());
            }
            println!(
                "  {:>3}  {:>14.1}  {:>27}  {:>8}  {}",
                inc.id,
                truth.axial_load.get(inc.id as usize).copied().unwrap_or(f64::NAN),
                if den > 0.0 { format!("{:.3}", (num / den).sqrt()) } else { "—".into() },
                correlation(&pairs).map_or("—".into(), |r| format!("{r:.3}")),
                if flagged.is_empty() { "none".into() } else { flagged.join(" ") }
            );
        }
        println!("\nThe mis-measured grains:");
        for (id, what) in &truth.corrupted {
            println!("  grain {id}: {what}");
        }
        println!(
            "\nFiles: {d}/campaign.toml (the manifest), {d}/fabric/ (CT tables), {d}/incNNN/grains.out (HEXRD),\n\
             {d}/incNNN/forces_true.csv (the truth), {d}/results.nc (netCDF: open with xarray, see examples/python/).\n\
             Run it yourself: grainforce run {d}/campaign.toml -o results.nc\n\
             done in {:.1} s (generation {:.1} s)",
            t0.elapsed().as_secs_f64(),
            t_gen,
            d = dir.display()
        );
    }
    Ok(if report.failed() > 0 { EXIT_FAILED } else { EXIT_OK })
}

/// Pearson correlation of the pairs.
fn correlation(p: &[(f64, f64)]) -> Option<f64> {
    let n = p.len() as f64;
    if p.len() < 2 {
        return None;
    }
    let (ma, mb) = (p.iter().map(|x| x.0).sum::<f64>() / n, p.iter().map(|x| x.1).sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (a, b) in p {
        sab += (a - ma) * (b - mb);
        saa += (a - ma).powi(2);
        sbb += (b - mb).powi(2);
    }
    (saa > 0.0 && sbb > 0.0).then(|| sab / (saa * sbb).sqrt())
}
