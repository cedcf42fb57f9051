//! Machinery every backdrive real-time process shares: the absolute clock, RT set-up, the TLSF
//! allocator, HDR histograms, iceoryx2 wiring, signal handling, the launcher ↔ child protocol,
//! and the generic stage loop. The launch configuration is the `backdrive-config` crate,
//! re-exported here as [`config`].

/// The launch configuration lives in `backdrive-config`; re-exported so that every
/// `backdrive_rt::config::…` path keeps working.
pub use backdrive_config as config;
/// The rule table of the numeric keys (`backdrive_config::ranges`).
pub use backdrive_config::ranges;

pub mod alloc;
pub mod child;
pub mod clock;
pub mod fsio;
pub mod heartbeat;
pub mod histo;
pub mod ipc;
pub mod rtsetup;
pub mod sem_service;
pub mod signals;
pub mod stage;
pub mod stats;
pub mod stdio;
pub mod waker;
