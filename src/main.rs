//! The `grainforce` command: parses the arguments and hands them to the library.
use clap::Parser;

fn main() {
    let args = grainforce::cli::Args::parse();
    grainforce::cli::enable_netcdf_probe(&args);
    std::process::exit(grainforce::cli::run(args));
}
