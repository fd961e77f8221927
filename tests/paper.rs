//! The paper's examples (Sect. 5).
