//! Strain to stress: Hooke's law, isotropic or with crystal anisotropy.
