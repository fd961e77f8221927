//! Writers of results: CSV tables, netCDF, VTK and plots.

pub mod atomic;
pub mod csv;
pub mod netcdf;
