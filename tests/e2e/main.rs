//! End-to-end tests of the `bevpilot` binary on the `tiny` preset.

mod harness;

mod cli;
mod dataset;
mod train_bev;
