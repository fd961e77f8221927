//! The command-line interface: arguments, commands, printing and exit codes.

use clap::Parser;

/// grainforce: contact forces between grains from X-ray CT and diffraction data.
#[derive(Debug, Parser)]
#[command(version, about)]
pub struct Args {}

/// Runs the command; returns the process exit code.
pub fn run(_args: Args) -> i32 {
    0
}
