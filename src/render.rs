//! `crowdnav render` (being written).
use std::path::Path;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long)]
    scenario: usize,
    #[command(flatten)]
    planner: crate::eval::PlannerArgs,
}

pub fn run(args: Args, _data: Option<&Path>) -> anyhow::Result<()> {
    anyhow::bail!("render is not available yet (scenario {}, {:?})", args.scenario, args.planner.planner)
}
