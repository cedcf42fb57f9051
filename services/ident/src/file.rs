//! What the three file kinds share: the TOML reader with its errors (the key and the line,
//! never other content of the file), the format version and the joint id.

use serde::de::DeserializeOwned;
use serde::Serialize;

/// Format version written by this crate; a file with another `version` is refused.
pub const FORMAT_VERSION: u32 = 1;

/// Why a calibration or model file was refused. `what` names the file kind
/// ("torque-sensor calibration", "friction model", "torque-offset map"); the caller prefixes
/// the file's path.
#[derive(Debug, Clone, PartialEq)]
pub struct FileError {
    pub what: &'static str,
    /// The offending key (`a_nm_per_v`, `points[3]`), when known.
    pub key: Option<String>,
    /// Its 1-based line, when known.
    pub line: Option<usize>,
    pub problem: Problem,
}

/// The reason inside a [`FileError`].
#[derive(Debug, Clone, PartialEq)]
pub enum Problem {
    /// Not TOML, an unknown or missing key, or a value of the wrong type (toml's message,
    /// without the file's text).
    Toml { message: String },
    /// `version` is not [`FORMAT_VERSION`].
    Version { found: u32 },
    /// The joint id is not 1–64 of `[A-Za-z0-9_.-]`.
    InvalidJointId { joint: String },
    /// The file was made for `file_joint`, not for `expected_joint`.
    WrongJoint { file_joint: String, expected_joint: String },
    /// A value that must be finite is not.
    NotFinite { value: f64 },
    /// A map with a point count outside `1..=max`.
    PointCount { count: usize, max: usize },
    /// A map point's θ_L is not above the previous point's.
    NotIncreasing { previous_rad: f64, theta_l_rad: f64 },
    /// A coefficient outside its plausible range ([`backdrive_config::plausible`]: the value
    /// and the bound).
    Implausible(backdrive_config::plausible::Implausible),
}

impl std::fmt::Display for FileError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.what)?;
        if let Some(line) = self.line {
            write!(f, ": line {line}")?;
        }
        if let Some(key) = &self.key {
            write!(f, ": `{key}`")?;
        }
        match &self.problem {
            Problem::Toml { message } => write!(f, ": {}", message.trim_end()),
            Problem::Version { found } => {
                write!(f, ": unsupported format version {found}, expected {FORMAT_VERSION}")
            }
            Problem::InvalidJointId { joint } => write!(f, ": invalid joint id {joint:?} (1-64 of [A-Za-z0-9_.-])"),
            Problem::WrongJoint { file_joint, expected_joint } => {
                write!(f, ": the file is for joint '{file_joint}', expected joint '{expected_joint}'")
            }
            Problem::NotFinite { value } => write!(f, ": {value} is not finite"),
            Problem::PointCount { count, max } => write!(f, ": {count} points, expected 1..={max}"),
            Problem::NotIncreasing { previous_rad, theta_l_rad } => {
                write!(f, ": theta_l_rad not strictly increasing ({previous_rad} then {theta_l_rad})")
            }
            Problem::Implausible(e) => write!(f, ": {e}"),
        }
    }
}

impl std::error::Error for FileError {}

/// Joint ids the files accept: 1–64 of `[A-Za-z0-9_.-]` (no whitespace, nothing to quote).
pub fn is_valid_joint_id(joint: &str) -> bool {
    !joint.is_empty()
        && joint.len() <= 64
        && joint.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'))
}

fn line_of(text: &str, offset: usize) -> usize {
    text.as_bytes()[..offset.min(text.len())].iter().filter(|&&b| b == b'\n').count() + 1
}

/// Line of the value of top-level `key` (its `index`-th element for an array), if present.
pub(crate) fn line_of_key(text: &str, key: &str, index: Option<usize>) -> Option<usize> {
    let doc = toml_edit::ImDocument::parse(text).ok()?;
    let (k, v) = doc.as_table().get_key_value(key)?;
    let span = match index {
        Some(i) => v.as_array().and_then(|a| a.get(i)).and_then(|x| x.span()),
        None => None,
    }
    .or_else(|| v.span())
    .or_else(|| k.span())?;
    Some(line_of(text, span.start))
}

/// The checks after deserialising: builds a [`FileError`] located at `key` (array `index`).
pub(crate) struct Locator<'a> {
    pub(crate) text: &'a str,
    pub(crate) what: &'static str,
}

impl Locator<'_> {
    pub(crate) fn error(&self, key: &str, index: Option<usize>, problem: Problem) -> FileError {
        let name = match index {
            Some(i) => format!("{key}[{i}]"),
            None => key.to_string(),
        };
        FileError { what: self.what, key: Some(name), line: line_of_key(self.text, key, index), problem }
    }

    /// `version` is [`FORMAT_VERSION`] and `joint` is valid and equals `expected_joint`.
    pub(crate) fn check_header(&self, version: u32, joint: &str, expected_joint: &str) -> Result<(), FileError> {
        if version != FORMAT_VERSION {
            return Err(self.error("version", None, Problem::Version { found: version }));
        }
        if !is_valid_joint_id(joint) {
            return Err(self.error("joint", None, Problem::InvalidJointId { joint: joint.to_string() }));
        }
        if joint != expected_joint {
            return Err(self.error(
                "joint",
                None,
                Problem::WrongJoint { file_joint: joint.to_string(), expected_joint: expected_joint.to_string() },
            ));
        }
        Ok(())
    }

    /// `value` of coefficient `rule_key` (`points[].offset_nm`), reported at `key` (array
    /// `index`), is within its plausible range for `cfg` ([`backdrive_config::plausible`]).
    pub(crate) fn check_plausible(
        &self,
        cfg: &backdrive_config::LaunchConfig,
        file_key: &str,
        rule_key: &str,
        (key, index): (&str, Option<usize>),
        value: f64,
    ) -> Result<(), FileError> {
        let bound = backdrive_config::plausible::bound(cfg, file_key, rule_key)
            .unwrap_or_else(|| panic!("{file_key} `{rule_key}` has no rule in backdrive_config::plausible"));
        bound.check(value).map_err(|e| self.error(key, index, Problem::Implausible(e)))
    }

    pub(crate) fn check_finite(&self, key: &str, value: f64) -> Result<(), FileError> {
        if value.is_finite() {
            Ok(())
        } else {
            Err(self.error(key, None, Problem::NotFinite { value }))
        }
    }
}

/// Deserialises `text` as TOML; a syntax error, an unknown or missing key or a wrong type
/// names the key (serde's path) and the line toml gives.
pub(crate) fn from_toml<T: DeserializeOwned>(text: &str, what: &'static str) -> Result<T, FileError> {
    let de = toml::Deserializer::new(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let message = inner.message().to_string();
        let key = match path.as_str() {
            "." | "" => ["unknown field `", "missing field `"]
                .iter()
                .find_map(|p| message.strip_prefix(p))
                .and_then(|r| r.split('`').next())
                .map(str::to_string),
            p => Some(p.to_string()),
        };
        // toml's span of an error inside an array is the whole array's: locate the element.
        let element = key.as_deref().and_then(|k| {
            let (name, rest) = k.split_once('[')?;
            line_of_key(text, name, Some(rest.strip_suffix(']')?.parse().ok()?))
        });
        let line = element.or_else(|| inner.span().map(|s| line_of(text, s.start)));
        FileError { what, key, line, problem: Problem::Toml { message } }
    })
}

/// Serialises `value` as TOML after a `# comment` line: serde and toml write the data, then
/// the layout is tidied (floats in shortest round-trip form with an exponent outside
/// 1e-4..1e15, so 1e-300 is not 300 zeros; an array of arrays one element a line).
pub(crate) fn to_toml<T: Serialize>(comment: &str, value: &T) -> String {
    let body = toml::to_string(value).expect("plain structs of numbers and strings serialise");
    let mut doc: toml_edit::DocumentMut = body.parse().expect("toml's own output parses");
    for (_, item) in doc.as_table_mut().iter_mut() {
        if let Some(v) = item.as_value_mut() {
            tidy(v, true);
        }
    }
    format!("# {comment}\n{doc}")
}

fn tidy(v: &mut toml_edit::Value, top: bool) {
    use toml_edit::Value;
    match v {
        Value::Float(f) => {
            if let Ok(mut n) = float_repr(*f.value()).parse::<Value>() {
                *n.decor_mut() = f.decor().clone();
                *v = n;
            }
        }
        Value::Array(a) => {
            a.iter_mut().for_each(|e| tidy(e, false));
            if top && a.iter().any(|e| e.is_array()) {
                a.iter_mut().for_each(|e| e.decor_mut().set_prefix("\n    "));
                a.set_trailing_comma(true);
                a.set_trailing("\n");
            }
        }
        _ => {}
    }
}

/// Shortest text that parses back to exactly `x`, a TOML float.
fn float_repr(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || (1e-4..1e15).contains(&a) {
        let s = format!("{x}");
        if s.contains('.') {
            s
        } else {
            format!("{s}.0")
        }
    } else {
        format!("{x:e}")
    }
}
