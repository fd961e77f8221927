//! Assembly of the GEM system `K f = b` (Eqs. 6–10 of the paper).
