//! Library error type: every variant carries what was expected and what was found.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    /// A config field holds a value outside its allowed range.
    #[error("config field `{field}` = {value}: {expected}")]
    ConfigField {
        field: String,
        value: String,
        expected: String,
    },

    /// A config document does not deserialize (unknown key, wrong type, missing field).
    #[error("config {origin}: {message}")]
    Config { origin: String, message: String },

    /// A checkpoint file or directory is unreadable, corrupt, truncated or incomplete.
    #[error("{}: {reason}", path.display())]
    Checkpoint { path: PathBuf, reason: String },

    /// A stage produced NaN or infinite values (a diverged checkpoint, an overflowing option).
    #[error("{what}: non-finite values ({found}); refusing to return them")]
    NonFinite { what: String, found: String },

    /// A data record (TFRecord framing or checksum, protobuf, parquet page) is corrupt; the
    /// reader can skip it and go on.
    #[error("{origin}: {reason}")]
    CorruptData { origin: String, reason: String },

    #[error("{0}")]
    Msg(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn msg(m: impl Into<String>) -> Self {
        Error::Msg(m.into())
    }

    /// Whether this is corrupt *data* that a reader may skip (`--skip-corrupt`), as opposed to a
    /// missing file or a bug.
    pub fn is_corrupt_data(&self) -> bool {
        matches!(self, Error::CorruptData { .. })
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    pub fn checkpoint(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::Checkpoint {
            path: path.into(),
            reason: reason.into(),
        }
    }

    pub fn field(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        expected: impl Into<String>,
    ) -> Self {
        Error::ConfigField {
            field: field.into(),
            value: value.to_string(),
            expected: expected.into(),
        }
    }
}

/// Reads a whole file, naming it in the error.
pub fn read_to_string(path: &std::path::Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// Reads and parses a JSON file, naming it in the error.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> Result<T> {
    let text = read_to_string(path)?;
    serde_json::from_str(&text).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })
}
