//! End-to-end tests: the real `autorecon` binary started on port 0 with its own data
//! directory and database, driven over HTTP and its command line, on captures the tests
//! generate. One test binary, a module per area, so that the whole pipeline is linked once.

mod common;

mod bad_input;
mod browser;
mod decompose;
mod exports;
mod hostile;
mod jobs;
mod reconstruct;
mod run;
mod scale;
mod sfm;
mod webdriver;
mod workspace;
