//! Stand-alone front end of the predictor CLI (the `crowdnav` binary mounts the same pieces):
//! `cargo run --release -p crowdnav-predictor --example predictor_cli -- train --loss uaw --out W`.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use crowdnav_predictor::cli::{BenchArgs, PredictorCommand, run, run_bench};

#[derive(Parser)]
struct Cli {
    /// Directory holding hbs.csv (default: $CROWDNAV_DATA_DIR, then the user cache).
    #[arg(long, global = true, value_name = "DIR")]
    data: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    #[command(flatten)]
    Predictor(PredictorCommand),
    /// `crowdnav bench predictor`.
    Bench(BenchArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let data = cli.data.as_deref();
    match cli.cmd {
        Cmd::Predictor(c) => run(c.with_data_dir(data)),
        Cmd::Bench(b) => run_bench(b.with_data_dir(data)),
    }
}
