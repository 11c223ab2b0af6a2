//! One module per `gousm` subcommand: its `Args` (clap) and its `run`.

pub mod demo;
pub mod eval;
pub mod goapp;
pub mod infer;
pub mod occlusion;
pub mod rectify;
pub mod run;
pub mod synth;
