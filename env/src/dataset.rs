//! Reading `hbs.csv`, the HBS shared-space recording (spec `environment.md` §1).
//!
//! The parser is hand-written rather than generic because every error must name the file and the
//! line, and because the file is read on every process start (43 459 rows, ~4 MB).

use std::fmt;
use std::path::{Path, PathBuf};

use sha2::Digest;

/// What kind of road user a track is. Bikes are read but ignored by the simulator (spec §14.1 item 9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Label {
    Pedestrian,
    Car,
    Bike,
}

impl Label {
    fn parse(s: &str) -> Option<Label> {
        // The authors accept these spellings (spec §2 step 1).
        match s {
            "ped" | "pedestrian" => Some(Label::Pedestrian),
            "car" | "cart" | "veh" | "vehicle" => Some(Label::Car),
            "bike" => Some(Label::Bike),
            _ => None,
        }
    }
}

/// One row of the file. Numbers are float32, as the authors' `torch.float()` makes them (spec §12):
/// parsed as f64 and rounded once, like pandas + torch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    pub frame_id: u32,
    pub agent_id: u32,
    pub x: f32,
    pub y: f32,
    pub label: Label,
    pub timestamp: f32,
    pub vx: f32,
    pub vy: f32,
}

/// A malformed dataset: which file, which line (1-based, the header is line 1), what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct DataError {
    pub file: PathBuf,
    pub line: Option<usize>,
    pub message: String,
}

impl fmt::Display for DataError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(line) => write!(f, "{}:{}: {}", self.file.display(), line, self.message),
            None => write!(f, "{}: {}", self.file.display(), self.message),
        }
    }
}

/// The columns the simulator needs, by header name (their order in the file does not matter).
/// Set to `1` to load a recording other than the published `hbs.csv` (its sha256 unchecked).
pub const OTHER_DATA_ENV: &str = "CROWDNAV_OTHER_DATA";

const REQUIRED: [&str; 8] = ["frame_id", "agent_id", "pos_x", "pos_y", "label", "timestamp", "vel_x", "vel_y"];

/// The whole recording, rows in file order.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub path: PathBuf,
    pub rows: Vec<Row>,
}

impl Dataset {
    /// Reads and parses the file, and checks it is the published `hbs.csv` (its sha256) unless
    /// [`OTHER_DATA_ENV`] is `1`.
    pub fn load(path: impl AsRef<Path>) -> Result<Dataset, DataError> {
        let path = path.as_ref();
        let text =
            std::fs::read_to_string(path).map_err(|e| DataError { file: path.to_path_buf(), line: None, message: format!("cannot read the dataset: {e}") })?;
        let data = Self::parse(path, &text)?;
        // A copy cut at a line boundary parses, and silently gives other scenarios and splits.
        let sum: String = sha2::Sha256::digest(text.as_bytes()).iter().map(|b| format!("{b:02x}")).collect();
        if sum != crate::data_dir::HBS_SHA256 && std::env::var_os(OTHER_DATA_ENV).is_none_or(|v| v != "1") {
            return Err(DataError {
                file: path.to_path_buf(),
                line: None,
                message: format!(
                    "sha256 {sum} is not the published recording's ({}): a truncated or edited copy? `crowdnav data fetch --force` restores it; set {OTHER_DATA_ENV}=1 to use a different file on purpose",
                    crate::data_dir::HBS_SHA256
                ),
            });
        }
        Ok(data)
    }

    /// Parses the CSV text; `path` is only used in error messages.
    pub fn parse(path: &Path, text: &str) -> Result<Dataset, DataError> {
        let err = |line: Option<usize>, message: String| DataError { file: path.to_path_buf(), line, message };
        let mut lines = text.lines().enumerate();
        let (_, header) = lines.next().ok_or_else(|| err(None, "the file is empty".into()))?;
        let names: Vec<&str> = header.split(',').map(|s| s.trim()).collect();
        let mut col = [0usize; REQUIRED.len()];
        for (slot, want) in col.iter_mut().zip(REQUIRED) {
            *slot = names.iter().position(|n| *n == want).ok_or_else(|| err(Some(1), format!("missing column `{want}` (header is `{}`)", header.trim())))?;
        }
        let mut rows = Vec::with_capacity(text.len() / 96);
        let mut fields: Vec<&str> = Vec::with_capacity(names.len());
        for (index, line) in lines {
            let line_no = index + 1;
            let line = line.trim_end_matches('\r');
            if line.trim().is_empty() {
                continue;
            }
            fields.clear();
            fields.extend(line.split(','));
            if fields.len() != names.len() {
                return Err(err(Some(line_no), format!("expected {} fields, found {}", names.len(), fields.len())));
            }
            let int = |k: usize| -> Result<u32, DataError> {
                let s = fields[col[k]].trim();
                s.parse::<u32>()
                    .or_else(|_| match s.parse::<f64>() {
                        // pandas writes integer columns as "12.0" after a round trip; accept exact values.
                        Ok(v) if v.fract() == 0.0 && (0.0..=u32::MAX as f64).contains(&v) => Ok(v as u32),
                        _ => Err(()),
                    })
                    .map_err(|_| err(Some(line_no), format!("column `{}`: `{s}` is not a non-negative integer", REQUIRED[k])))
            };
            let num = |k: usize| -> Result<f32, DataError> {
                let s = fields[col[k]].trim();
                match s.parse::<f64>() {
                    Ok(v) if v.is_finite() => Ok(v as f32),
                    _ => Err(err(Some(line_no), format!("column `{}`: `{s}` is not a finite number", REQUIRED[k]))),
                }
            };
            let label_text = fields[col[4]].trim();
            let label = Label::parse(label_text)
                .ok_or_else(|| err(Some(line_no), format!("column `label`: unknown label `{label_text}` (expected ped, car or bike)")))?;
            rows.push(Row { frame_id: int(0)?, agent_id: int(1)?, x: num(2)?, y: num(3)?, label, timestamp: num(5)?, vx: num(6)?, vy: num(7)? });
        }
        if rows.is_empty() {
            return Err(err(None, "the file has a header but no data rows".into()));
        }
        Ok(Dataset { path: path.to_path_buf(), rows })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str = "frame_id,agent_id,pos_x,pos_y,label,scene_id,timestamp,vel_x,vel_y\n";

    fn parse(body: &str) -> Result<Dataset, DataError> {
        Dataset::parse(Path::new("x.csv"), &format!("{HEADER}{body}"))
    }

    #[test]
    fn parses_rows_as_float32() {
        let d = parse("0,1,49.9172189066497,41.06,ped,0,0.0,0.4,-0.7\r\n1,1116,1,2,car,0,0.5,0,0\r\n").unwrap();
        assert_eq!(d.rows.len(), 2);
        assert_eq!(d.rows[0].x, 49.9172189066497f64 as f32);
        assert_eq!(d.rows[1].label, Label::Car);
        assert_eq!(d.rows[1].timestamp, 0.5);
    }

    #[test]
    fn reports_file_and_line_of_a_bad_number() {
        let e = parse("0,1,1,2,ped,0,0,0,0\n1,1,abc,2,ped,0,0.5,0,0\n").unwrap_err();
        assert_eq!(e.line, Some(3));
        assert!(e.to_string().starts_with("x.csv:3: column `pos_x`"), "{e}");
    }

    #[test]
    fn reports_wrong_field_count_unknown_label_and_nan() {
        assert_eq!(parse("0,1,1,2,ped,0,0\n").unwrap_err().line, Some(2));
        let e = parse("0,1,1,2,tram,0,0,0,0\n").unwrap_err();
        assert!(e.message.contains("unknown label `tram`"), "{e}");
        let e = parse("0,1,NaN,2,ped,0,0,0,0\n").unwrap_err();
        assert!(e.message.contains("not a finite number"), "{e}");
        let e = parse("-3,1,1,2,ped,0,0,0,0\n").unwrap_err();
        assert!(e.message.contains("`frame_id`"), "{e}");
    }

    #[test]
    fn reports_a_missing_column() {
        let e = Dataset::parse(Path::new("y.csv"), "frame_id,agent_id,pos_x,label\n0,1,2,ped\n").unwrap_err();
        assert_eq!(e.line, Some(1));
        assert!(e.message.contains("missing column `pos_y`"), "{e}");
    }

    #[test]
    fn empty_files_are_errors() {
        assert!(Dataset::parse(Path::new("z.csv"), "").is_err());
        assert!(Dataset::parse(Path::new("z.csv"), HEADER).is_err());
        assert!(Dataset::load("/nonexistent/hbs.csv").unwrap_err().message.contains("cannot read"));
    }
}
