//! `grainforce report`: what a results file says, per increment.

use super::{CliError, ReportArgs, EXIT_OK};
use crate::output::netcdf::read_results;
use crate::output::report::build_report;

pub(super) fn run(a: ReportArgs) -> Result<i32, CliError> {
    let results = read_results(&a.results).map_err(CliError::usage)?;
    let report = build_report(&results, &a.results, a.increment).map_err(CliError::usage)?;
    if a.json {
        println!("{}", report.to_json());
    } else {
        print!("{}", report.render());
    }
    Ok(EXIT_OK)
}
