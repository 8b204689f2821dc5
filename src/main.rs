//! `bevpilot`: one subcommand per pipeline stage, plus `pipeline` for all of
//! them. Parsing is in [`cli`], each command in [`cmd`]; the library crates
//! do the work.

mod cli;
mod cmd;

use clap::Parser;

fn main() {
    if let Err(e) = cmd::run(cli::Cli::parse()) {
        eprintln!("error: {e}");
        for cause in e.chain().skip(1) {
            eprintln!("  caused by: {cause}");
        }
        std::process::exit(1);
    }
}
