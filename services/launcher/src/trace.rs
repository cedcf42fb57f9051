//! A run's `trace.csv`, loaded whole for the offline tools (scenarios, calibration,
//! identification), through the typed rows of `backdrive-report`.

use backdrive_report::TraceRow;
use std::path::Path;

/// A loaded `trace.csv`.
pub struct Trace {
    pub rows: Vec<TraceRow>,
}

impl Trace {
    pub fn load(path: &Path) -> Result<Trace, String> {
        Ok(Trace { rows: backdrive_report::read_trace(path)? })
    }
    /// One column, e.g. `t.col(|r| r.t_s)`.
    pub fn col(&self, f: impl Fn(&TraceRow) -> f64) -> Vec<f64> {
        self.rows.iter().map(f).collect()
    }
}
