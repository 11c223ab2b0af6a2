//! `gousm`: the GOUSM depth command. Every subcommand lives in its own module under `cli/`.

mod cli;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "gousm",
    version,
    about = "Occlusion-aware stereo depth (GOUSM) for vehicles"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Occlusion mask (paper Sec 3.1, Eq 7-8) from one left disparity map.
    Occlusion(cli::occlusion::Args),
    /// GOAPP post-processing (paper Alg 2): refill occluded pixels of a disparity map.
    Goapp(cli::goapp::Args),
    /// Evaluate a predicted disparity against ground truth (paper Sec 5.1 metrics).
    Eval(cli::eval::Args),
    /// Render synthetic stereo pairs with exact disparity and occlusion ground truth.
    Synth(cli::synth::Args),
    /// Run the network on one stereo pair.
    Infer(cli::infer::Args),
    /// Rectify a stereo pair of a calibrated camera (KITTI or OpenCV calibration file).
    Rectify(cli::rectify::Args),
    /// The on-vehicle runtime: camera frames in over iceoryx2, disparity/occlusion/depth out.
    Run(cli::run::Args),
    /// Camera + runtime + sink as separate processes for a few seconds, then a latency table.
    Demo(cli::demo::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Occlusion(a) => cli::occlusion::run(a),
        Command::Goapp(a) => cli::goapp::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Synth(a) => cli::synth::run(a),
        Command::Infer(a) => cli::infer::run(a),
        Command::Rectify(a) => cli::rectify::run(a),
        Command::Run(a) => cli::run::run(a),
        Command::Demo(a) => cli::demo::run(a),
    };
    if let Err(e) = result {
        // One line for the user: the whole context chain, no backtrace.
        eprintln!("gousm: {e:#}");
        std::process::exit(1);
    }
}
