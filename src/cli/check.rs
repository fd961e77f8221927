//! `grainforce check`: validate a campaign without solving.

use super::{CheckArgs, CliError};
use crate::campaign::check::check;

pub(super) fn run(a: CheckArgs) -> Result<i32, CliError> {
    let report = check(&a.manifest).map_err(CliError::usage)?;
    print!("{}", report.render());
    Ok(report.exit_code())
}
