//! `crowdnav scenarios`: the scenario list, or the excluded indices with their reasons.

use std::path::Path;

use clap::ValueEnum;
use serde::Serialize;

use crate::config::{Config, load_scenarios};
use crate::output::{Format, print_table};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SplitArg {
    Validation,
    Train,
    Test,
    All,
}

impl SplitArg {
    pub fn split(self) -> Option<crowdnav_env::Split> {
        match self {
            SplitArg::Validation => Some(crowdnav_env::Split::Validation),
            SplitArg::Train => Some(crowdnav_env::Split::Train),
            SplitArg::Test => Some(crowdnav_env::Split::Test),
            SplitArg::All => None,
        }
    }

    pub fn name(self) -> &'static str {
        self.split().map_or("all", |s| s.name())
    }
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Which scenarios to list.
    #[arg(long, value_enum, default_value_t = SplitArg::All)]
    split: SplitArg,
    /// List the 30 excluded scenario indices and why each is excluded, instead.
    #[arg(long)]
    excluded: bool,
    /// Output format.
    #[arg(long, value_enum, default_value_t)]
    format: Format,
    /// TOML config whose [env.splits] section changes the extraction.
    #[arg(long, value_name = "FILE")]
    config: Option<std::path::PathBuf>,
}

/// One scenario as listed.
#[derive(Serialize)]
struct Entry {
    id: usize,
    split: &'static str,
    vehicle_id: u32,
    length_frames: usize,
    first_dataset_frame: u32,
    last_dataset_frame: u32,
    start: [f32; 2],
    goal: [f32; 2],
    /// Seconds from reset to the timeout step: (L + extended_time_out − 5)·dt.
    time_limit_s: f64,
    pedestrians: usize,
    other_vehicles: usize,
}

pub fn run(args: Args, data: Option<&Path>) -> anyhow::Result<()> {
    let cfg = Config::load(args.config.as_deref())?;
    let set = load_scenarios(data, &cfg.env)?;
    if args.excluded {
        match args.format {
            Format::Json => println!("{}", serde_json::to_string_pretty(&set.excluded)?),
            Format::Table => {
                let rows: Vec<Vec<String>> = set.excluded.iter().map(|e| vec![e.id.to_string(), e.vehicle_id.to_string(), e.reason.to_string()]).collect();
                print_table(&["id", "vehicle", "reason"], &rows);
            }
        }
        return Ok(());
    }
    let dt = cfg.env.time_step;
    let entries: Vec<Entry> = set
        .scenarios
        .iter()
        .filter(|s| args.split.split().is_none_or(|sp| s.split == sp))
        .map(|s| Entry {
            id: s.id,
            split: s.split.name(),
            vehicle_id: s.vehicle_id,
            length_frames: s.length,
            first_dataset_frame: s.dataset_frames[0],
            last_dataset_frame: *s.dataset_frames.last().expect("non-empty"),
            start: s.start(),
            goal: s.goal,
            time_limit_s: (s.length + cfg.env.extended_time_out + 1 - crowdnav_env::HISTORY) as f64 * dt,
            pedestrians: s.pedestrians.len(),
            other_vehicles: s.vehicles.len(),
        })
        .collect();
    match args.format {
        Format::Json => println!("{}", serde_json::to_string_pretty(&entries)?),
        Format::Table => {
            let rows: Vec<Vec<String>> = entries
                .iter()
                .map(|e| {
                    vec![
                        e.id.to_string(),
                        e.split.to_string(),
                        e.vehicle_id.to_string(),
                        e.length_frames.to_string(),
                        format!("{}-{}", e.first_dataset_frame, e.last_dataset_frame),
                        format!("({:.1}, {:.1})", e.start[0], e.start[1]),
                        format!("({:.1}, {:.1})", e.goal[0], e.goal[1]),
                        format!("{:.1}", e.time_limit_s),
                        e.pedestrians.to_string(),
                        e.other_vehicles.to_string(),
                    ]
                })
                .collect();
            print_table(&["id", "split", "vehicle", "frames", "dataset frames", "start", "goal", "limit s", "peds", "cars"], &rows);
            println!("{} scenarios ({} excluded: crowdnav scenarios --excluded)", entries.len(), set.excluded.len());
        }
    }
    Ok(())
}
