//! Test support: statistics and scenario helpers.
