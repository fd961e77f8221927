//! Matching diffraction grains to CT grains, and the frame transform between them.
