//! The campaign manifest and the time-series driver.
