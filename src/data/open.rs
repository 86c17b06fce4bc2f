//! Opening a registry dataset by name, with the directory and the name in every error.

use super::registry::Registry;
use super::rlds::ReadOptions;
use super::source::OpenedDataset;
use crate::{Error, Result};
use std::path::Path;

/// Opens `dir` as dataset `name` (or an alias) of `registry`.
pub fn open_dataset(
    dir: &Path,
    name: &str,
    registry: &Registry,
    opts: ReadOptions,
) -> Result<OpenedDataset> {
    OpenedDataset::open(dir, name, registry, opts)
        .map_err(|e| Error::msg(format!("opening {} as `{name}`: {e}", dir.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_the_directory_and_the_dataset() {
        let dir = tempfile::tempdir().unwrap();
        let reg = Registry::load(None).unwrap();
        let e = open_dataset(dir.path(), "fractl", &reg, ReadOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.starts_with(&format!("opening {} as `fractl`: ", dir.path().display()))
                && e.contains("unknown dataset `fractl`"),
            "{e}"
        );
    }
}
