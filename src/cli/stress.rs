//! `grainforce stress`: diffraction grains to stresses, before any solve.

use super::{CliError, StrainFormatArg, StressArgs, EXIT_OK};
use crate::constitutive::Material;
use crate::strain::{stress_table, write_strain_table, write_stress_table, QualityFilter, ReadOptions, StrainFormat};

pub(super) fn run(a: StressArgs) -> Result<i32, CliError> {
    super::check_output_dir(&a.output, "-o")?;
    if let Some(p) = &a.strain_out {
        super::check_output_dir(p, "--strain-out")?;
    }
    let material = Material::read(&a.material).map_err(CliError::usage)?;
    let length_unit = a.length_unit.as_deref().map(str::parse).transpose().map_err(CliError::usage)?;
    let format = match a.format {
        StrainFormatArg::Hexrd => StrainFormat::Hexrd,
        StrainFormatArg::Imaged11 => StrainFormat::Imaged11,
        StrainFormatArg::Midas => StrainFormat::Midas,
        StrainFormatArg::Table => StrainFormat::Table,
    };
    let options = ReadOptions {
        length_unit,
        filter: QualityFilter { min_completeness: a.min_completeness, max_chi2: a.max_chi2, min_npks: a.min_npks },
        ..ReadOptions::for_material(&material)
    };
    let table = stress_table(&a.input, format, &material, &options).map_err(CliError::usage)?;
    write_stress_table(&a.output, &table).map_err(CliError::failed)?;
    if let Some(p) = &a.strain_out {
        write_strain_table(p, &table).map_err(CliError::failed)?;
    }
    if !a.quiet {
        println!("{}: {} grains, {} rejected by the quality filters", a.input.display(), table.rows.len(), table.rejected.len());
        for (id, why) in table.rejected.iter().take(20) {
            println!("  rejected grain {id}: {why}");
        }
        if table.rejected.len() > 20 {
            println!("  … and {} more", table.rejected.len() - 20);
        }
        println!("material: {}", table.material);
        println!("stresses: {}", a.output.display());
    }
    Ok(EXIT_OK)
}
