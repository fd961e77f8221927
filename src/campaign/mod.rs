//! The campaign manifest and the time-series driver; [`increment`] processes one load increment
//! (the `solve` command, and each increment of a `run`).

pub mod increment;
pub mod manifest;
pub mod load;
pub mod check;
pub mod run;
pub mod demo;
pub mod digest;
