//! The netCDF-4 results file of a campaign.
