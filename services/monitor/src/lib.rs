//! `backdrive monitor`: a read-only terminal view (ratatui) of a running `backdrive launch`.
//!
//! The data model ([`Snapshot`]) is what the launcher answers to a `status` request on its
//! control socket; it is separate from the rendering ([`ui::render`]), so a test renders one
//! frame of live data into a buffer ([`render_to_string`]). The monitor only reads: it never
//! sends anything but `status` requests, and a monitor (or its terminal) that goes away leaves
//! the pipeline as it was.

pub mod app;
pub mod model;
pub mod ui;

pub use app::{render_to_string, run_frames, run_tui, Action, App};
pub use model::{Percentiles, PlantView, Snapshot, StageView, SwapView};
