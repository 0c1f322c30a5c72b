//! The SfM stage on COLMAP.
