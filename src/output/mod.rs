//! Writers of results: CSV tables, netCDF, VTK and plots.

pub mod atomic;
pub mod csv;
pub mod netcdf;
pub mod plot;
pub mod report;
pub mod vtk;
