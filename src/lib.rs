//! # grainforce
//!
//! Contact forces between grains from X-ray data, with the granular element method (GEM) of
//! Andrade & Avila (2011): per-grain force balance, moment balance and the average-stress identity
//! `V_p σ̄_p = Σ_α sym(f_α ⊗ x_α)` (Eq. 5), assembled with Newton's third law into a sparse
//! over-determined system `K f = b` (Eqs. 6–10) and solved.
//!
//! The modules follow the pipeline: [`fabric`] (grains, contacts, boundaries) and [`strain`]
//! (3DXRD grain files) are read, [`constitutive`] turns strains into stresses, [`assemble`] builds
//! `K` and `b`, [`solve`] finds the forces, [`diagnostics`] measures the fit and the macroscopic
//! stress, [`output`] writes tables, netCDF and pictures, and [`campaign`] drives a loading
//! sequence. [`synth`] generates packings whose true forces are known.
//!
//! Conventions: SI units internally; tension positive; the force of a contact is the force on
//! `grain_a` exerted by `grain_b` (or the boundary); normal force reported positive in compression;
//! Voigt order `xx yy zz yz xz xy` with tensor shear components.
#![deny(missing_docs)]

pub mod assemble;
pub mod campaign;
pub mod cli;
pub mod constitutive;
pub mod diagnostics;
pub mod error;
pub mod fabric;
pub mod output;
pub mod probe;
pub mod solve;
pub mod strain;
pub mod synth;
pub mod tensor;
pub mod units;
