//! `grainforce merge`: the part files of a sharded run into one results file.

use super::{command_line, CliError, MergeArgs, EXIT_OK};
use crate::output::netcdf::{merge, write_results};

pub(super) fn run(a: MergeArgs) -> Result<i32, CliError> {
    if let Some(p) = a.parts.iter().find(|p| **p == a.output) {
        return Err(CliError::usage(anyhow::anyhow!("{}: the output is also a part; write the merge to a new file", p.display())));
    }
    let mut file = merge(&a.parts).map_err(CliError::usage)?;
    file.meta.history = format!("{}\n{}", file.meta.history, command_line());
    write_results(&a.output, &file).map_err(CliError::failed)?;
    if !a.quiet {
        let ids = file.increment_ids();
        println!(
            "merged {} part file(s): {} increment(s) ({}), {} grains, {} contacts → {}",
            a.parts.len(),
            ids.len(),
            match (ids.first(), ids.last()) {
                (Some(f), Some(l)) => format!("ids {f} to {l}"),
                _ => "none".into(),
            },
            file.grain_ids.len(),
            file.contacts.len(),
            a.output.display()
        );
    }
    Ok(EXIT_OK)
}
