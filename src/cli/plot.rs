//! `grainforce plot`: the figures of a results file.

use super::{CliError, PlotArgs, EXIT_OK};
use crate::output::netcdf::read_results;
use crate::output::plot::{parse_axes, plot_results, PlotError, PlotOptions};

pub(super) fn run(a: PlotArgs) -> Result<i32, CliError> {
    let axes = match &a.axes {
        Some(s) => Some(parse_axes(s).ok_or_else(|| {
            CliError::usage(anyhow::anyhow!("--axes '{s}': expected two different axes among x, y, z, e.g. xz"))
        })?),
        None => None,
    };
    let slab = match &a.slab {
        Some(s) => Some(crate::units::parse_length(s).map_err(|e| CliError::usage(anyhow::anyhow!("--slab '{s}': {e}")))?),
        None => None,
    };
    let results = read_results(&a.results).map_err(CliError::usage)?;
    let opts = PlotOptions { increment: a.increment, axes, slab };
    let out = plot_results(&results, &a.results, &a.output, &opts).map_err(|e| match e {
        PlotError::NoIncrement { .. } | PlotError::Projection { .. } => CliError::usage(e),
        _ => CliError::failed(e),
    })?;
    if !a.quiet {
        for n in &out.notes {
            eprintln!("note: {n}");
        }
        if let Some(id) = out.increment {
            println!("increment {id}: {} contact segments drawn", out.contacts_drawn);
        }
        for f in &out.files {
            println!("wrote {}", f.display());
        }
    }
    Ok(EXIT_OK)
}
