//! Generated packings with exactly known, statically admissible force networks.
