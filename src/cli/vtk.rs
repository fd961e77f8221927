//! `grainforce export-vtk`: the force network of every increment as VTK files and a `.pvd`.

use super::{CliError, ExportVtkArgs, VtkFormatArg, EXIT_OK};
use crate::output::netcdf::read_results;
use crate::output::vtk::{export_vtk, VtkFormat};

pub(super) fn run(a: ExportVtkArgs) -> Result<i32, CliError> {
    let results = read_results(&a.results).map_err(CliError::usage)?;
    let format = match a.format {
        VtkFormatArg::Vtp => VtkFormat::PolyData,
        VtkFormatArg::Vtu => VtkFormat::UnstructuredGrid,
    };
    let out = export_vtk(&results, &a.output, format).map_err(CliError::failed)?;
    if !a.quiet {
        println!("wrote {} files and {}", out.files.len(), out.collection.display());
    }
    Ok(EXIT_OK)
}
