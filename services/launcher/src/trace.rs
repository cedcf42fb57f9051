//! A run's `trace.csv`, loaded whole for the offline tools (scenarios, calibration,
//! identification), through the typed rows of `backdrive-report`.

use backdrive_report::TraceRow;
use std::path::{Path, PathBuf};

/// A `trace.csv` that could not be read or parsed ([`Trace::load`]). `backdrive-report`
/// reports it as text for now; the text names the file.
#[derive(Debug)]
pub struct TraceError {
    pub path: PathBuf,
    pub why: String,
}

impl std::fmt::Display for TraceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.why)
    }
}

impl std::error::Error for TraceError {}

/// A loaded `trace.csv`.
pub struct Trace {
    pub rows: Vec<TraceRow>,
}

impl Trace {
    pub fn load(path: &Path) -> Result<Trace, TraceError> {
        let rows = backdrive_report::read_trace(path)
            .map_err(|e| TraceError { path: path.to_path_buf(), why: e.to_string() })?;
        Ok(Trace { rows })
    }
    /// One column, e.g. `t.col(|r| r.t_s)`.
    pub fn col(&self, f: impl Fn(&TraceRow) -> f64) -> Vec<f64> {
        self.rows.iter().map(f).collect()
    }
}
