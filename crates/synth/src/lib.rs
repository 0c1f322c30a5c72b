//! Procedural object-centric test scenes with exact ground truth.
