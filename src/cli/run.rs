//! `grainforce run`: a whole campaign into one results file, with a progress bar and a summary.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicUsize, Ordering};

use indicatif::{ProgressBar, ProgressStyle};

use super::{command_line, CliError, RunArgs, EXIT_FAILED, EXIT_OK, EXIT_USAGE};
use crate::campaign::manifest::Manifest;
use crate::campaign::run::{run_campaign, NoProgress, Progress, RunOptions, RunRow, Shard};

/// An indicatif bar: increments done, grains and contacts processed, time left.
struct Bar {
    bar: ProgressBar,
    grains: AtomicUsize,
    contacts: AtomicUsize,
    failed: AtomicUsize,
}

impl Progress for Bar {
    fn start(&self, total: usize, reused: usize) {
        self.bar.set_length(total as u64);
        if reused > 0 {
            self.bar.println(format!("resuming: {reused} increment(s) already done"));
        }
    }
    fn done(&self, row: &RunRow) {
        let g = self.grains.fetch_add(row.grains, Ordering::Relaxed) + row.grains;
        let c = self.contacts.fetch_add(row.contacts, Ordering::Relaxed) + row.contacts;
        let f = self.failed.fetch_add(usize::from(row.failed()), Ordering::Relaxed) + usize::from(row.failed());
        if row.failed() {
            self.bar.println(format!("increment {}: {}", row.id, row.message));
        }
        self.bar.set_message(format!("{g} grains, {c} contacts{}", if f > 0 { format!(", {f} failed") } else { String::new() }));
        self.bar.inc(1);
    }
    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

pub(super) fn run(a: RunArgs) -> Result<i32, CliError> {
    super::check_output_dir(&a.output, "-o")?;
    if let Some(p) = &a.summary {
        super::check_output_dir(p, "--summary")?;
    }
    let m = Manifest::read(&a.manifest).map_err(CliError::usage)?;
    let solver = a.solver(&m.solver.params()).map_err(|e| CliError::usage(anyhow::anyhow!(e)))?;
    let shard = a.shard.as_deref().map(str::parse::<Shard>).transpose().map_err(|e| CliError::usage(anyhow::anyhow!(e)))?;
    if a.threads == Some(0) {
        return Err(CliError::usage(anyhow::anyhow!("--threads 0: give at least one thread")));
    }
    let opts = RunOptions {
        solver,
        flag_outliers: a.flag_outliers.then_some(true),
        increments: a.increments.clone(),
        shard,
        resume: a.resume,
        threads: a.threads,
        force_std: a.force_std,
        history: command_line(),
    };
    let show = !a.quiet && std::io::stderr().is_terminal();
    let report = if show {
        let bar = ProgressBar::new(0).with_style(
            ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} increments · {msg} · ETA {eta}")
                .expect("a valid template"),
        );
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
        let p = Bar { bar, grains: AtomicUsize::new(0), contacts: AtomicUsize::new(0), failed: AtomicUsize::new(0) };
        run_campaign(&m, &opts, &a.output, &p)
    } else {
        run_campaign(&m, &opts, &a.output, &NoProgress)
    };
    let report = report.map_err(|e| match e {
        crate::campaign::run::RunError::Input(_) | crate::campaign::run::RunError::Option(_) | crate::campaign::run::RunError::Incompatible { .. } | crate::campaign::run::RunError::Resume { .. } => CliError::usage(e),
        _ => CliError::failed(e),
    })?;
    if let Some(p) = &a.summary {
        let json = serde_json::to_string_pretty(&report.rows).expect("rows serialise");
        crate::output::atomic::write_atomic(p, |w| w.write_all(json.as_bytes())).map_err(CliError::failed)?;
    }
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    let failed = report.failed();
    if !a.quiet {
        println!("grainforce run: campaign '{}', {} increment(s)\n", m.name, report.rows.len());
        print!("{}", report.table());
        println!("\nresults  {}   ({:.1} s{})", report.output.display(), report.seconds, if failed > 0 { format!(", {failed} increment(s) failed") } else { String::new() });
    }
    if failed > 0 {
        eprintln!("error: {failed} of {} increment(s) failed (their status and reason are in the results file)", report.rows.len());
        // Not one increment's inputs could be read (missing or malformed files): the run could
        // not start (issue 7's exit 2), though the results file records each reason.
        let input = crate::output::netcdf::status::INPUT_ERROR;
        if !report.rows.is_empty() && report.rows.iter().all(|r| r.status == input) {
            eprintln!("error: no increment could start: every one's input files are missing or malformed (the reasons are in the results file; `grainforce check {}` lists them)", a.manifest.display());
            return Ok(EXIT_USAGE);
        }
        return Ok(EXIT_FAILED);
    }
    Ok(EXIT_OK)
}
