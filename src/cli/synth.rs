//! `grainforce synth`: a generated packing with its exactly known force network, as tables.

use std::path::Path;

use super::{command_line, CliError, SynthArgs, EXIT_OK};
use crate::fabric::{tables, Dim, GrainStresses};
use crate::output::csv::write_forces;
use crate::synth::{generate, Admissibility, CorruptCount, Corruption, CorruptionMode, Noise, NoiseStd, SynthParams, Synthetic};
use crate::tensor::{Mat3, Vec3};

/// The generator's parameters from the arguments.
pub(super) fn params(a: &SynthArgs) -> Result<SynthParams, CliError> {
    let dim = Dim::from_n(a.dim).ok_or_else(|| CliError::usage(anyhow::anyhow!("--dim {}: must be 2 or 3", a.dim)))?;
    let given = a.stress.as_deref().unwrap_or(if dim == Dim::Three { "-1e5,-1.6e5,-1e5" } else { "-1e5,-1.6e5" });
    let s: Vec<f64> = given
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| CliError::usage(anyhow::anyhow!("--stress '{given}': expected comma-separated numbers (Pa), e.g. -1e5,-1.6e5,-1e5")))?;
    if s.len() != dim.n() {
        return Err(CliError::usage(anyhow::anyhow!("--stress '{given}': give {} principal stresses (Pa) for a {}D packing", dim.n(), dim.n())));
    }
    let boundary_stress = Mat3::from_diagonal(&Vec3::new(s[0], s[1], if dim == Dim::Three { s[2] } else { 0.0 }));
    Ok(SynthParams {
        dim,
        n_grains: a.grains,
        seed: a.seed,
        friction: a.friction,
        polydispersity: a.polydispersity,
        mean_radius: a.mean_radius,
        boundary_stress,
        admissibility: if a.equilibrium_only { Admissibility::EquilibriumOnly } else { Admissibility::Exact },
        noise: a.noise.map(|s| Noise { std: NoiseStd::Relative(s) }),
        corrupt: (a.corrupt > 0).then(|| Corruption { grains: CorruptCount::Count(a.corrupt), mode: CorruptionMode::Scale { factor: a.corrupt_factor } }),
        ..SynthParams::default()
    })
}

/// Writes the tables of `syn` into `dir`.
pub(super) fn write_tables(dir: &Path, syn: &Synthetic, header: &str) -> Result<(), CliError> {
    std::fs::create_dir_all(dir).map_err(|e| CliError::failed(anyhow::anyhow!("cannot create {}: {e}", dir.display())))?;
    // The tables belong together: all of them replaced, or none.
    crate::output::atomic::all_or_none(|| {
        tables::write_grains(&dir.join("grains.csv"), &syn.fabric, header)?;
        tables::write_contacts(&dir.join("contacts.csv"), &syn.fabric, header)?;
        tables::write_stress(&dir.join("stress.csv"), &syn.fabric, &syn.stresses, header)?;
        tables::write_boundaries(&dir.join("boundaries.toml"), &syn.fabric, header)?;
        write_forces(&dir.join("forces_true.csv"), &syn.fabric, &syn.true_forces, &format!("{header}\nthe TRUE forces of the generated network"))?;
        // The truth behind stress.csv: what a noise or outlier study compares against.
        let truth = GrainStresses::from_stresses(syn.true_stress.clone());
        tables::write_stress(&dir.join("stress_true.csv"), &syn.fabric, &truth, &format!("{header}\nthe TRUE grain stresses (Eq. 5 of the true forces), before noise and corruption"))?;
        let ids: Vec<i64> = syn.corrupted.iter().map(|&g| syn.fabric.grains[g].id.0).collect();
        tables::write_grain_list(&dir.join("corrupted.csv"), &ids, &format!("{header}\nthe grains whose stress in stress.csv was corrupted (the outliers to find)"))
    })
    .map_err(CliError::failed)
}

pub(super) fn run(a: SynthArgs) -> Result<i32, CliError> {
    let p = params(&a)?;
    let syn = generate(&p).map_err(CliError::failed)?;
    let mut header = format!("grainforce {} synthetic packing\n{}", env!("CARGO_PKG_VERSION"), command_line());
    // A 2D packing's volume is its area times a thickness that the tables do not hold.
    let thickness = (p.dim == crate::fabric::Dim::Two).then_some(p.thickness);
    if let Some(t) = thickness {
        header += &format!("\n2D, thickness {t:?} m: give it to solve as --thickness {t:?} (SI units)");
    }
    write_tables(&a.output, &syn, &header)?;
    if !a.quiet {
        let c = &syn.fabric;
        println!(
            "{} grains, {} contacts, box volume {:.4e} m³, {} corrupted grains → {}",
            c.grains.len(),
            c.contacts.len(),
            syn.volume,
            syn.corrupted.len(),
            a.output.display()
        );
        println!(
            "solve it: grainforce solve --grains {d}/grains.csv --contacts {d}/contacts.csv --stress {d}/stress.csv --boundaries {d}/boundaries.toml{t} -o forces.csv",
            d = a.output.display(),
            t = thickness.map(|t| format!(" --thickness {t:?}")).unwrap_or_default()
        );
    }
    Ok(EXIT_OK)
}
