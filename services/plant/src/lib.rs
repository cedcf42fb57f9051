//! Loopback plant: simulated joint hardware for backdrive, and the pipeline's miss oracle.
pub mod friction;
pub mod joint_a;
pub mod joint_b;
pub mod optical_sensor;
pub mod process;
pub mod rng;
pub mod torque_encoder;
pub mod two_mass;

pub use process::run;
