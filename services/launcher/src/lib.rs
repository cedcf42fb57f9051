//! The `backdrive` launcher: reads `launch.toml`, checks the host, starts the five real-time
//! processes and the recorder with RT priority and affinity, supervises them, stops them
//! safely, and reports loop timing from their HDR histograms.
pub mod bounded_line;
pub mod calibrate;
pub mod config_check;
pub mod control;
pub mod error;
pub mod exit;
pub mod hotswap;
pub mod identify;
pub mod inproc;
pub mod latency_plot;
pub mod launch;
pub mod monitor;
pub mod plot;
pub mod replay;
pub mod report;
pub mod runfolder;
pub mod scenario;
pub mod status;
pub mod supervisor;
pub mod trace;
