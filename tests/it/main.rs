//! Integration tests: the library on exact and independent data, and the binary on fixture files.
//! One test binary (`tests/it/`), its topics as modules.

mod common;
mod dem;
mod paper;
mod campaign_run;
mod cli_solve;
mod generated;
mod contact_points;
mod admm;
