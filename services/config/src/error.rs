//! The typed errors of a configuration: [`ConfigError`] (file, line, key, message) as the
//! caller sees it, and [`Violation`] (key, message), what a check finds before the key's line is
//! looked up.

use std::fmt;

/// A configuration error: which key, on which line, and why (`key` empty: the file as a whole,
/// e.g. it cannot be read).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    pub file: String,
    pub line: Option<usize>,
    pub key: String,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.line, self.key.is_empty()) {
            // The file as a whole (it cannot be read): no key to name.
            (_, true) => write!(f, "{}: {}", self.file, self.message),
            (Some(l), false) => write!(f, "{}:{}: key `{}`: {}", self.file, l, self.key, self.message),
            (None, false) => write!(f, "{}: key `{}`: {}", self.file, self.key, self.message),
        }
    }
}

impl std::error::Error for ConfigError {}

/// A range/consistency violation found by [`crate::LaunchConfig::validate`], before line lookup.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Violation {
    pub key: String,
    pub message: String,
}
