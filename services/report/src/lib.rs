//! backdrive-report: the one typed schema of a run folder's `report.json` and `trace.csv`.
//!
//! The launcher writes `report.json` by building a [`Report`] and serialising it; the stages
//! write their stage-specific figures (`stats/<stage>.json` → `extra`) through the same extra
//! types ([`PlantExtra`], [`ControllerExtra`], …); the recorder writes `trace.csv` one
//! [`TraceRow`] per cycle through a [`TraceWriter`]. Every reader (the launcher's scenarios,
//! calibration and swap accounting, the benchmarks, the tests) reads them back through these
//! types: no reader indexes either file by string keys or column names.
//!
//! The JSON names and nesting are those `report.json` always had (see the README); the
//! figures shared with the stages' own stats files are `backdrive_rt`'s ([`Summary`],
//! [`Counters`], [`TimingSummary`], [`LoopAllocations`], [`RtOutcome`]), reused, not copied.

mod float;
pub mod inputs;
pub mod report;
pub mod rowfmt;
pub mod trace;

pub use backdrive_config::{ClockMode, Trigger};
pub use backdrive_rt::alloc::AllocStats;
pub use backdrive_rt::histo::{Counters, Summary, TimingSummary};
pub use backdrive_rt::rtsetup::RtOutcome;
pub use backdrive_rt::stats::{LoopAllocations, StageStats};
pub use inputs::{read_inputs, InputRow, InputWriter};
pub use report::*;
pub use trace::{read_trace, trace_header, trace_rows, ReadTraceError, TraceRow, TraceWriter};
