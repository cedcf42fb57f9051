//! sensor-reader
