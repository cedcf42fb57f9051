//! Reading a `launch.toml`: parsing with the offending key and its line, and the `--set`
//! overrides (the keys they may change are [`crate::keys`]'s).

use crate::{check_set_key, ConfigError, LaunchConfig, SetOrigin};

/// Applies `key = value` overrides of `origin` to a `launch.toml` text and validates the result.
/// A value that is not TOML is taken as a string. Only the keys [`check_set_key`] allows for
/// `origin` are accepted.
pub fn with_overrides(text: &str, sets: &[String], file: &str, origin: SetOrigin) -> Result<LaunchConfig, ConfigError> {
    let mut doc: toml_edit::DocumentMut = text.parse().map_err(|e: toml_edit::TomlError| ConfigError {
        file: file.into(),
        line: None,
        key: "(document)".into(),
        message: e.to_string(),
    })?;
    for set in sets {
        let bad =
            |key: &str, message: String| ConfigError { file: "--set".into(), line: None, key: key.into(), message };
        let Some((key, value)) = set.split_once('=') else {
            return Err(bad(set, "expected key=value".into()));
        };
        let (key, value) = (key.trim(), value.trim());
        if let Err(e) = check_set_key(key, origin) {
            return Err(bad(key, e.reason().into()));
        }
        // Numbers, booleans, quoted strings, arrays and tables are TOML; a bare word is a string
        // (`inject_fault=nan` is the word, not the float).
        let toml_like = value.starts_with(|c: char| c.is_ascii_digit() || "+-.\"'[{".contains(c))
            || value == "true"
            || value == "false";
        let v: toml_edit::Value = if toml_like {
            value.parse().map_err(|e| bad(key, format!("`{value}` is not a TOML value: {e}")))?
        } else {
            toml_edit::Value::from(value)
        };
        let parts: Vec<&str> = key.split('.').collect();
        let mut table = doc.as_table_mut();
        for p in &parts[..parts.len() - 1] {
            let item = table.entry(p).or_insert_with(|| {
                let mut t = toml_edit::Table::new();
                t.set_implicit(true);
                toml_edit::Item::Table(t)
            });
            table = item.as_table_mut().ok_or_else(|| bad(key, format!("`{p}` is not a table")))?;
        }
        table.insert(parts[parts.len() - 1], toml_edit::Item::Value(v));
    }
    let out = doc.to_string();
    LaunchConfig::parse(&out, &format!("{file} with --set {}", sets.join(" ")))
}

fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].bytes().filter(|&b| b == b'\n').count() + 1
}

/// Finds the line of a dotted key path (`stages.plant.core`) in the document, or of its
/// deepest existing parent.
pub fn line_of_key(text: &str, key: &str) -> Option<usize> {
    let doc = toml_edit::ImDocument::parse(text.to_string()).ok()?;
    let mut item: &toml_edit::Item = doc.as_item();
    let mut best: Option<usize> = None;
    for part in key.split('.') {
        let Some((k, v)) = item.as_table_like().and_then(|t| t.get_key_value(part)) else {
            break; // a missing key: its deepest existing parent's line
        };
        if let Some(span) = k.span().or_else(|| v.span()) {
            best = Some(line_of(text, span.start));
        }
        item = v;
    }
    best
}

impl LaunchConfig {
    /// Parses and validates `text` (named `file` in messages).
    pub fn parse(text: &str, file: &str) -> Result<LaunchConfig, ConfigError> {
        let de = toml::Deserializer::new(text);
        let cfg: LaunchConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let line = inner.span().map(|s| line_of(text, s.start));
            let message = inner.message().to_string();
            // serde_path_to_error's path already ends in the offending key.
            let key = match path.as_str() {
                "." | "" => match message.strip_prefix("unknown field `") {
                    Some(rest) => rest.split('`').next().unwrap_or("").to_string(),
                    None => "(document)".to_string(),
                },
                p => p.to_string(),
            };
            ConfigError { file: file.into(), line, key, message }
        })?;
        if let Some(v) = cfg.validate().into_iter().next() {
            return Err(ConfigError {
                file: file.into(),
                line: line_of_key(text, &v.key),
                key: v.key,
                message: v.message,
            });
        }
        Ok(cfg)
    }

    /// Reads (a regular file only: [`crate::read_regular`]) and validates a file.
    pub fn load(path: &std::path::Path) -> Result<LaunchConfig, ConfigError> {
        let file = path.display().to_string();
        let text = crate::read_regular(path).map_err(|e| ConfigError {
            file: file.clone(),
            line: None,
            key: String::new(),
            message: format!("cannot read the configuration: {e} (give another with --config)"),
        })?;
        Self::parse(&text, &file)
    }
}
