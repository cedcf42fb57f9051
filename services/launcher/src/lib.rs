//! The `backdrive` launcher.
pub mod hostcheck;
