//! `grainforce merge`: the part files of a sharded run into one results file, streamed one
//! increment at a time ([`MergePlan`]).

use super::{command_line, CliError, MergeArgs, EXIT_OK};
use crate::output::netcdf::MergePlan;

pub(super) fn run(a: MergeArgs) -> Result<i32, CliError> {
    super::check_output_dir(&a.output, "-o")?;
    if let Some(p) = a.parts.iter().find(|p| **p == a.output) {
        return Err(CliError::usage(anyhow::anyhow!("{}: the output is also a part; write the merge to a new file", p.display())));
    }
    // Parts that cannot be merged or read are bad input (exit 2); a failed write is exit 1.
    let mut plan = MergePlan::new(&a.parts).map_err(CliError::usage)?;
    plan.meta.history = format!("{}\n{}", plan.meta.history, command_line());
    // A part found malformed only when its increments are read is bad input too.
    let file = plan.write(&a.output).map_err(|e| if a.parts.iter().any(|p| p == e.path()) { CliError::usage(e) } else { CliError::failed(e) })?;
    if !a.quiet {
        let ids = &file.increment_ids;
        println!(
            "merged {} part file(s): {} increment(s) ({}), {} grains, {} contacts → {}",
            a.parts.len(),
            ids.len(),
            match (ids.first(), ids.last()) {
                (Some(f), Some(l)) => format!("ids {f} to {l}"),
                _ => "none".into(),
            },
            file.grains,
            file.contacts,
            a.output.display()
        );
    }
    Ok(EXIT_OK)
}
