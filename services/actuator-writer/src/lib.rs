//! actuator-writer
