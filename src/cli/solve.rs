//! `grainforce solve`: one increment from its tables.

use super::{command_line, CliError, SolveArgs, EXIT_OK};
use crate::campaign::increment::{process_counted, read_inputs, IncrementInputs, VolumeSpec};
use crate::output::csv::write_forces;
use crate::solve::progress::{with_progress, SolveProgress};
use std::io::IsTerminal;

/// Runs `f` with a spinner on stderr (when `show`) that follows the long solvers (the ADMM over
/// grains and its exact balance: minutes at 10⁵ grains); it is cleared when `f` returns.
fn with_solver_progress<R>(show: bool, f: impl FnOnce() -> R) -> R {
    if !show {
        return f();
    }
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_style(indicatif::ProgressStyle::with_template("{spinner} {msg} [{elapsed}]").expect("valid template"));
    let b = bar.clone();
    let out = with_progress(move |p| b.set_message(describe(p)), f);
    bar.finish_and_clear();
    out
}

/// A progress report as the spinner's message.
fn describe(p: &SolveProgress) -> String {
    match *p {
        SolveProgress::Admm { iterations, primal, dual, .. } => format!("ADMM over grains: iteration {iterations}, residuals {primal:.1e}× / {dual:.1e}× tolerance"),
        SolveProgress::Balance { round, steps, imbalance } => format!("exact balance, round {round}: {steps} CGLS steps, imbalance {imbalance:.1e}× its stop"),
    }
}

pub(super) fn run(a: SolveArgs) -> Result<i32, CliError> {
    super::check_output_dir(&a.output, "-o")?;
    if let Some(p) = &a.summary {
        super::check_output_dir(p, "--summary")?;
    }
    let units = a.units.resolve().map_err(CliError::usage)?;
    let params = a.solver.resolve().map_err(|e| CliError::usage(anyhow::anyhow!(e)))?;
    let inputs = IncrementInputs {
        grains: a.grains.clone(),
        contacts: a.contacts.clone(),
        stress: Some(a.stress.clone()),
        boundaries: a.boundaries.clone(),
        units,
        dim: None,
    };
    for (v, name) in [(a.volume, "--volume"), (a.thickness, "--thickness")] {
        if let Some(v) = v {
            if !(v.is_finite() && v > 0.0) {
                return Err(CliError::usage(anyhow::anyhow!("{name} {v}: must be positive")));
            }
        }
    }
    let (fabric, stresses) = read_inputs(&inputs).map_err(CliError::usage)?;
    if a.thickness.is_some() && fabric.dim == crate::fabric::Dim::Three {
        return Err(CliError::usage(anyhow::anyhow!("--thickness is for 2D tables (the out-of-plane thickness of the specimen); {} is 3D: give --volume instead", a.grains.display())));
    }
    let vol = VolumeSpec { volume: a.volume.map(|v| v * units.volume()), thickness: a.thickness.map(|t| t * units.length()) };
    let factors = crate::solve::reuse::FactorCache::disabled();
    let result = match with_solver_progress(!a.quiet && std::io::stderr().is_terminal(), || process_counted(fabric, stresses, &params, &vol, &factors)) {
        Ok(r) => r,
        // Contacts without a normal cannot take a friction cone, and a table without contacts
        // has nothing to solve: bad input (exit 2), not a failed solve.
        Err(f) if matches!(f.error, crate::solve::SolveError::MissingNormals { .. } | crate::solve::SolveError::Empty) => {
            return Err(CliError::usage(anyhow::anyhow!("{}: {}", a.contacts.display(), f.error)));
        }
        Err(f) => {
            // The structural counts (and the rank, where known) of what could not be solved,
            // printed and in --summary: a script reading it finds why, not a missing file.
            let summary = crate::campaign::increment::Summary::failed(&params.method.to_string(), &f);
            if let Some(p) = &a.summary {
                let json = serde_json::to_string_pretty(&summary).expect("summary serialises");
                crate::output::atomic::write_atomic(p, |w| w.write_all(json.as_bytes())).map_err(CliError::failed)?;
            }
            if !a.quiet {
                print!("{}", summary.render());
            }
            return Err(CliError::failed(f.error));
        }
    };
    let header = format!("grainforce {} forces\n{}", env!("CARGO_PKG_VERSION"), command_line());
    write_forces(&a.output, &result.fabric, &result.solution.forces, &header).map_err(CliError::failed)?;
    let warnings = crate::campaign::check::physics_warnings(&result.fabric, &result.stresses, &result.counts, None, result.volume.is_some(), 1e-3, vol.thickness);
    let summary = result.summary();
    if let Some(p) = &a.summary {
        let json = serde_json::to_string_pretty(&summary).expect("summary serialises");
        crate::output::atomic::write_atomic(p, |w| w.write_all(json.as_bytes())).map_err(CliError::failed)?;
    }
    for w in &warnings {
        eprintln!("warning: {}", w.render());
    }
    if !a.quiet {
        print!("{}", summary.render());
        println!("forces            {}", a.output.display());
    }
    Ok(EXIT_OK)
}
