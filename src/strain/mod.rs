//! Per-grain elastic strains and orientations from 3D X-ray diffraction (HEXRD, ImageD11, MIDAS).

pub mod matching;
