//! `grainforce bench`: timings and peak memory of generation, assembly and solves on generated
//! 3D packings (seeded), for the performance targets of the issues. Not a test: numbers depend on
//! the machine; the accuracy column is checked against the generator's exact forces.

use std::time::Instant;

use super::{BenchArgs, CliError, EXIT_OK};
use crate::assemble::{assemble, AssembleParams};
use crate::fabric::Dim;
use crate::solve::{analyse, lsq_normal, lsq_qr, row_weights, Weighting};
use crate::synth::{generate, Admissibility, SynthParams};

/// Peak resident set size of this process (VmHWM), bytes.
pub fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Resets the peak RSS counter (Linux: write 5 to clear_refs), so that each size reports its own.
fn reset_peak() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn gib(b: Option<u64>) -> String {
    b.map(|b| format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)).unwrap_or_else(|| "?".into())
}

pub(super) fn run(a: BenchArgs) -> Result<i32, CliError> {
    let mut sizes = a.sizes.clone();
    if a.million {
        sizes.push(1_000_000);
    }
    println!("grainforce bench: 3D generated packings (seed {}), least squares; machine: {} threads", a.seed, rayon::current_num_threads());
    println!("{:>9} {:>9} {:>10} | {:>8} {:>8} {:>8} {:>8} {:>8} | {:>9} {:>10}", "grains", "contacts", "unknowns", "gen s", "asm s", "rank s", "solve s", "qr s", "error", "peak RSS");
    for &n in &sizes {
        reset_peak();
        let t = Instant::now();
        let p = SynthParams { dim: Dim::Three, n_grains: n, seed: a.seed, admissibility: Admissibility::EquilibriumOnly, ..SynthParams::default() };
        let syn = generate(&p).map_err(CliError::failed)?;
        let t_gen = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let sys = assemble(&syn.fabric, &syn.stresses, &AssembleParams::default());
        let t_asm = t.elapsed().as_secs_f64();
        let w = row_weights(&sys, Weighting::Unit);
        let t = Instant::now();
        let rank = if a.skip_rank { None } else { Some(analyse(&sys, &w, 1e8)) };
        let t_rank = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (x, _) = lsq_normal(&sys, &w);
        let t_solve = t.elapsed().as_secs_f64();
        let t_qr = if a.qr {
            let t = Instant::now();
            let _ = lsq_qr(&sys, &w);
            format!("{:>8.2}", t.elapsed().as_secs_f64())
        } else {
            format!("{:>8}", "-")
        };
        let f = sys.forces(&x);
        let scale = syn.true_forces.iter().map(|v| v.norm()).fold(0.0, f64::max);
        let err = f.iter().zip(&syn.true_forces).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max) / scale;
        println!(
            "{:>9} {:>9} {:>10} | {:>8.2} {:>8.2} {:>8.2} {:>8.2} {} | {:>9.1e} {:>10}{}",
            n,
            syn.fabric.contacts.len(),
            sys.unknowns.len(),
            t_gen,
            t_asm,
            t_rank,
            t_solve,
            t_qr,
            err,
            gib(peak_rss()),
            rank.map(|r| format!("   cond ≈ {:.1e}", r.condition)).unwrap_or_default()
        );
    }
    Ok(EXIT_OK)
}
