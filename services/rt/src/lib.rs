//! Machinery every backdrive real-time process shares: the absolute clock, RT set-up, the TLSF
//! allocator, HDR histograms, iceoryx2 wiring, signal handling, the launcher ↔ child protocol,
//! and the generic stage loop. The launch configuration is its own crate, `backdrive-config`,
//! which every crate that reads it depends on directly.

pub mod alloc;
pub mod child;
pub mod clock;
pub mod fsio;
pub mod heartbeat;
pub mod histo;
pub mod inbox;
pub mod ipc;
pub mod live;
pub mod rtsetup;
pub mod sem_service;
pub mod signals;
pub mod stage;
pub mod stats;
pub mod stdio;
pub mod waker;
