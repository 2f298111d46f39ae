//! Locating the shared dataset and golden files for the conformance tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use crowdnav_env::{EnvConfig, ScenarioSet};

pub use crowdnav_env::testkit::{data_dir, golden_dir};

/// The scenarios with the default split configuration, extracted once per test binary.
pub fn scenarios() -> Arc<ScenarioSet> {
    static SET: OnceLock<Arc<ScenarioSet>> = OnceLock::new();
    SET.get_or_init(|| {
        let path = data_dir().join(crowdnav_env::data_dir::HBS_FILE);
        Arc::new(crowdnav_env::load_scenarios(&path, &EnvConfig::default()).expect("hbs.csv loads"))
    })
    .clone()
}

/// A small CSV reader for the golden files: header names to values per row.
pub struct Table {
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

impl Table {
    pub fn read(path: PathBuf) -> Table {
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut lines = text.lines();
        let header = lines.next().unwrap().split(',').map(str::to_string).collect();
        let rows = lines.filter(|l| !l.is_empty()).map(|l| l.split(',').map(str::to_string).collect()).collect();
        Table { header, rows }
    }

    pub fn col(&self, name: &str) -> usize {
        self.header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"))
    }

    pub fn get<'a>(&self, row: &'a [String], name: &str) -> &'a str {
        &row[self.col(name)]
    }

    pub fn f64(&self, row: &[String], name: &str) -> Option<f64> {
        let s = self.get(row, name);
        if s.is_empty() { None } else { Some(s.parse().unwrap()) }
    }
}
