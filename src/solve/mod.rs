//! Solvers for the GEM system.
