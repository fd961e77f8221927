//! `grainforce demo`: a synthetic loading sequence whose true forces are known, written as tables
//! and solved, with the error of the recovered forces and the grains that do not fit.

use std::time::Instant;

use rayon::prelude::*;

use super::synth::write_tables;
use super::{CliError, DemoArgs, EXIT_FAILED, EXIT_OK};
use crate::campaign::increment::{process, VolumeSpec};
use crate::solve::{Method, SolveParams};
use crate::synth::{generate, Admissibility, CorruptCount, Corruption, CorruptionMode, Noise, NoiseStd, SynthParams};
use crate::tensor::{Mat3, Vec3};

/// Axial (y) stress of increment k, Pa: a rising deviatoric load on a 100 kPa confinement.
fn axial(k: usize) -> f64 {
    -1e5 * (1.0 + 0.15 * k as f64)
}

pub(super) fn run(a: DemoArgs) -> Result<i32, CliError> {
    let t0 = Instant::now();
    let dir = a.dir.clone().unwrap_or_else(|| std::path::PathBuf::from("grainforce-demo"));
    let n_inc = a.increments;
    if !a.quiet {
        println!("grainforce demo: {} grains, {n_inc} load increments, stress noise 0.1 %, 3 mis-measured grains → {}", a.grains, dir.display());
    }
    let results: Vec<_> = (0..n_inc)
        .into_par_iter()
        .map(|k| {
            let p = SynthParams {
                n_grains: a.grains,
                seed: a.seed,
                friction: 0.5,
                boundary_stress: Mat3::from_diagonal(&Vec3::new(-1e5, axial(k), -1e5)),
                noise: Some(Noise { std: NoiseStd::Relative(1e-3) }),
                // Exact force and moment balance without the cone program (which takes a minute
                // at this size): a few contacts of the generated network may pull.
                admissibility: Admissibility::EquilibriumOnly,
                relax_iterations: 1500,
                corrupt: Some(Corruption { grains: CorruptCount::Count(3), mode: CorruptionMode::Scale { factor: 3.0 } }),
                ..SynthParams::default()
            };
            let syn = generate(&p).map_err(|e| format!("increment {k}: {e}"))?;
            let header = format!("grainforce demo, increment {k}");
            write_tables(&dir.join(format!("inc{k:03}")), &syn, &header).map_err(|e| format!("{:#}", e.error))?;
            let vol = VolumeSpec { volume: Some(syn.volume), thickness: None };
            let res = process(syn.fabric.clone(), syn.stresses.clone(), &SolveParams { method: Method::Equilibrium, ..Default::default() }, &vol)
                .map_err(|e| format!("increment {k}: {e}"))?;
            Ok::<_, String>((k, syn, res))
        })
        .collect();
    let mut failed = 0;
    if !a.quiet {
        println!("\n inc | grains contacts | rank    cond | rel.resid | σyy applied  reconstr. [kPa] | force error rms | top-misfit grains (true bad: *)");
        println!("-----+-----------------+--------------+-----------+--------------------------------+-----------------+--------------------------------");
    }
    for r in &results {
        match r {
            Ok((k, syn, res)) => {
                let s = res.summary();
                let num: f64 = res.solution.forces.iter().zip(&syn.true_forces).map(|(a, b)| (a - b).norm_squared()).sum();
                let den: f64 = syn.true_forces.iter().map(|b| b.norm_squared()).sum();
                let mut order: Vec<usize> = (0..res.misfit.len()).filter(|&i| res.misfit[i].is_some()).collect();
                order.sort_by(|&i, &j| res.misfit[j].unwrap().total_cmp(&res.misfit[i].unwrap()));
                let top: Vec<String> = order
                    .iter()
                    .take(5)
                    .map(|&i| format!("{}{}", syn.fabric.grains[i].id, if syn.corrupted.contains(&i) { "*" } else { "" }))
                    .collect();
                let rec = res.macro_reconstructed.map(|m| m[(1, 1)]).unwrap_or(f64::NAN);
                if !a.quiet {
                    println!(
                        " {k:>3} | {:>6} {:>8} | {:>5} {:>6.1e} | {:>9.2e} | {:>11.1} {:>11.1}      | {:>14.2e}  | {}",
                        s.grains,
                        s.contacts,
                        s.rank.unwrap_or(0),
                        s.condition.unwrap_or(f64::NAN),
                        s.relative_residual,
                        axial(*k) / 1e3,
                        rec / 1e3,
                        (num / den).sqrt(),
                        top.join(" ")
                    );
                }
            }
            Err(e) => {
                failed += 1;
                eprintln!("error: {e}");
            }
        }
    }
    if !a.quiet {
        println!(
            "\nThe tables of every increment are in {}/incNNN/ (forces_true.csv holds the true forces).\n\
             Solve one yourself: grainforce solve --grains {d}/inc000/grains.csv --contacts {d}/inc000/contacts.csv \
             --stress {d}/inc000/stress.csv --boundaries {d}/inc000/boundaries.toml -o forces.csv\n\
             done in {:.1} s",
            dir.display(),
            t0.elapsed().as_secs_f64(),
            d = dir.display()
        );
    }
    Ok(if failed > 0 { EXIT_FAILED } else { EXIT_OK })
}
