//! # edmpose-cli
//!
//! The `edmpose` command line, built on the `edmpose` library: the commands (estimate, track,
//! eval, render, synth-sequence, train, inspect, fk), evaluation scoring and tables, plots,
//! overlays and synthetic sequences. Everything a controller needs lives in the library; this
//! crate owns the tooling around it (clap, anyhow, plotters, training).

pub mod args;
pub mod commands;
pub mod output;
pub mod overlay;
pub mod plot;
pub mod score;
pub mod sequence;
