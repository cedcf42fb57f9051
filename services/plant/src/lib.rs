//! Loopback plant: simulated joint hardware for backdrive.
pub mod joint_a;
