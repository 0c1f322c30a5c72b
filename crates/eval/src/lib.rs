//! Metrics of the paper's evaluation.
