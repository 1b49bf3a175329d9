//! Reading TOML configuration (chip and model files) with errors that name the file,
//! the line and the key.
//!
//! Parsing is two-step, as everywhere in neurochip: serde fills raw structs marked
//! `deny_unknown_fields` (so a typo in a limit is an error, never silently ignored), then
//! each module validates the raw values into a checked type. Validation errors carry a
//! dotted key path; [`locate`] turns it back into a line number in the source text.

use std::fmt;
use std::path::{Path, PathBuf};

use toml::de::{DeTable, DeValue};

/// A configuration file could not be used. Always fatal for the command that read it.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file that was read.
    pub file: PathBuf,
    /// 1-based line of the offending key, when known.
    pub line: Option<usize>,
    /// Dotted key path (`cores[2].kernel_memory_words`), empty for whole-file problems.
    pub key: String,
    /// What is wrong, in words.
    pub reason: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        if !self.key.is_empty() {
            write!(f, ": key `{}`", self.key)?;
        }
        write!(f, ": {}", self.reason)
    }
}

impl std::error::Error for ConfigError {}

/// Reads a whole file into a string, mapping IO errors to [`ConfigError`].
pub fn read_text(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| ConfigError {
        file: path.to_path_buf(),
        line: None,
        key: String::new(),
        reason: format!("cannot read file: {e}"),
    })
}

/// Deserialises `text` (read from `path`) into a raw serde struct.
pub fn parse<T: serde::de::DeserializeOwned>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str::<T>(text).map_err(|e| {
        let line = e.span().map(|s| line_of(text, s.start));
        ConfigError {
            file: path.to_path_buf(),
            line,
            key: String::new(),
            reason: e.message().trim().to_string(),
        }
    })
}

/// 1-based line number of byte offset `at` in `text`.
pub fn line_of(text: &str, at: usize) -> usize {
    let at = at.min(text.len());
    text.as_bytes()[..at]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// Finds the line where the dotted key path (`a.b[3].c`) is defined in `text`.
/// Returns `None` when the path is not present literally (e.g. a defaulted key).
pub fn locate(text: &str, key: &str) -> Option<usize> {
    let doc = DeTable::parse(text).ok()?;
    let mut segments = Vec::new();
    for part in key.split('.') {
        let (name, rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if !name.is_empty() {
            segments.push(Seg::Key(name));
        }
        for idx in rest.split('[').filter(|s| !s.is_empty()) {
            segments.push(Seg::Index(idx.trim_end_matches(']').parse().ok()?));
        }
    }
    let mut table: &DeTable = doc.get_ref();
    let mut value: Option<&DeValue> = None;
    let mut span = None;
    for seg in segments {
        match seg {
            Seg::Key(k) => {
                if let Some(DeValue::Table(t)) = value {
                    table = t;
                }
                let (kspan, v) = table
                    .iter()
                    .find(|(name, _)| name.get_ref().as_ref() == k)?;
                span = Some(kspan.span());
                value = Some(v.get_ref());
            }
            Seg::Index(i) => {
                let DeValue::Array(items) = value? else {
                    return None;
                };
                let item = items.get(i)?;
                span = Some(item.span());
                value = Some(item.get_ref());
                if let DeValue::Table(t) = item.get_ref() {
                    table = t;
                }
            }
        }
    }
    span.map(|s| line_of(text, s.start))
}

enum Seg<'a> {
    Key(&'a str),
    Index(usize),
}

/// Collects validation problems for one file; reports the first (files are fixed one
/// mistake at a time, and the first is usually the cause of the rest).
pub struct Checker<'a> {
    path: &'a Path,
    text: &'a str,
}

impl<'a> Checker<'a> {
    /// A checker for the file at `path` whose contents are `text`.
    pub fn new(path: &'a Path, text: &'a str) -> Self {
        Checker { path, text }
    }

    /// An error about `key`, with its line looked up in the source.
    pub fn err(&self, key: impl Into<String>, reason: impl Into<String>) -> ConfigError {
        let key = key.into();
        ConfigError {
            file: self.path.to_path_buf(),
            line: locate(self.text, &key),
            key,
            reason: reason.into(),
        }
    }

    /// Checks `lo <= v <= hi`.
    pub fn range<T: PartialOrd + fmt::Display + Copy>(
        &self,
        key: impl Into<String>,
        v: T,
        lo: T,
        hi: T,
    ) -> Result<T, ConfigError> {
        if v < lo || v > hi {
            return Err(self.err(
                key,
                format!("value {v} is outside the allowed range {lo}..={hi}"),
            ));
        }
        Ok(v)
    }

    /// Checks that a float is finite and in `lo..=hi`.
    pub fn frange(
        &self,
        key: impl Into<String>,
        v: f64,
        lo: f64,
        hi: f64,
    ) -> Result<f64, ConfigError> {
        let key = key.into();
        if !v.is_finite() {
            return Err(self.err(key, format!("value {v} is not a finite number")));
        }
        self.range(key, v, lo, hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locates_nested_keys() {
        let text = "a = 1\n[b]\nc = 2\n[[d]]\ne = 3\n[[d]]\ne = 4\nf = [1, 2]\n";
        assert_eq!(locate(text, "a"), Some(1));
        assert_eq!(locate(text, "b.c"), Some(3));
        assert_eq!(locate(text, "d[1].e"), Some(7));
        assert_eq!(locate(text, "d[1].f[1]"), Some(8));
        assert_eq!(locate(text, "d[2].e"), None);
    }
}
