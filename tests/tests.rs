//! Integration tests: the library on exact and independent data, and the binary on fixture files.

mod common;
mod dem;
mod paper;
mod cli_solve;
