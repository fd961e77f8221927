//! Fit quality, outliers and the macroscopic stress.
