//! Dataset registry: per dataset its on-disk format, image and instruction keys, control rate
//! and action standardisation. Built-ins live in `registry.json` next to this file; users add
//! or override entries with their own JSON file of the same shape (no code changes).
//!
//! ```json
//! { "my_robot": { "format": "lerobot", "image_key": "observation.images.front",
//!                 "instruction_key": "task", "fps": 10,
//!                 "transform": {"action_keys": ["action"], "gripper": "invert"},
//!                 "proprio": ["observation.state"] } }
//! ```
//!
//! `proprio` (optional; absent = no proprio statistics) lists the state keys concatenated into
//! the proprio vector, as OpenVLA's `state_obs_keys`: a step key, a sliced key (`"key[0:6]"`,
//! `[a:]`, `[:b]`, negative bounds as Python) or `null` for one zero-padded dim
//! ([`super::proprio`]). The built-ins: fractal `base_pose_tool_reached ++ gripper_closed`
//! (POS_QUAT, 8-D), bridge `state[0:6], null, state[6:7]` (EEF_state, pad, gripper_state: 8-D),
//! `lerobot` `observation.state`.

use super::proprio::ProprioSpec;
use super::transforms::TransformSpec;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

const BUILTIN: &str = include_str!("registry.json");

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DataFormat {
    /// TFDS/RLDS directory of TFRecord shards.
    Rlds,
    /// LeRobot v2.x / v3.0 directory (meta/info.json + parquet).
    Lerobot,
}

/// A transform given by preset name or spelled out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TransformRef {
    Preset(String),
    Spec(TransformSpec),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    #[serde(default)]
    pub aliases: Vec<String>,
    pub format: DataFormat,
    /// Step key of the primary camera (RLDS: `observation/image`; LeRobot: feature name).
    pub image_key: String,
    /// Step or episode key of the language instruction (LeRobot: `task`).
    pub instruction_key: String,
    /// Control rate in Hz (`null`: read from the dataset, e.g. LeRobot `info.json`).
    pub fps: Option<f64>,
    pub transform: TransformRef,
    /// Split to read (RLDS).
    #[serde(default = "default_split")]
    pub split: String,
    /// State keys concatenated into the proprio vector (OpenVLA `state_obs_keys`; `null` = one
    /// zero dim); `None`: no proprio statistics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio: Option<ProprioSpec>,
}

fn default_split() -> String {
    "train".into()
}

impl DatasetConfig {
    pub fn transform_spec(&self) -> Result<TransformSpec> {
        match &self.transform {
            TransformRef::Spec(s) => Ok(s.clone()),
            TransformRef::Preset(p) => TransformSpec::preset(p).ok_or_else(|| {
                Error::field(
                    "transform",
                    p,
                    "a preset (rt1, bridge_orig, bridge_oxe) or an object {action_keys, gripper, drop_first, relabel_from_state}",
                )
            }),
        }
    }
}

/// Name → config, built-ins first, then user files.
#[derive(Debug, Clone)]
pub struct Registry {
    pub datasets: BTreeMap<String, DatasetConfig>,
}

fn parse(text: &str, origin: &str) -> Result<BTreeMap<String, DatasetConfig>> {
    let map: BTreeMap<String, DatasetConfig> =
        serde_json::from_str(text).map_err(|e| Error::Config {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
    for (name, c) in &map {
        c.transform_spec().map_err(|e| Error::Config {
            origin: origin.to_string(),
            message: format!("dataset `{name}`: {e}"),
        })?;
        if let Some(p) = &c.proprio {
            p.entries().map_err(|e| Error::Config {
                origin: origin.to_string(),
                message: format!("dataset `{name}`: {e}"),
            })?;
        }
    }
    Ok(map)
}

impl Registry {
    pub fn builtin() -> Self {
        Self {
            datasets: parse(BUILTIN, "built-in registry").expect("built-in registry.json is valid"),
        }
    }

    /// The built-ins, plus the entries of `file` when one is given (`--registry FILE.json`).
    pub fn load(file: Option<&Path>) -> Result<Self> {
        match file {
            Some(p) => Self::with_file(p),
            None => Ok(Self::builtin()),
        }
    }

    /// Built-ins plus the entries of `path` (which override same-named ones).
    pub fn with_file(path: &Path) -> Result<Self> {
        let mut r = Self::builtin();
        let text = crate::error::read_to_string(path)?;
        r.datasets
            .extend(parse(&text, &path.display().to_string())?);
        Ok(r)
    }

    /// Looks a dataset up by name or alias.
    pub fn get(&self, name: &str) -> Result<(&str, &DatasetConfig)> {
        if let Some((k, c)) = self.datasets.get_key_value(name) {
            return Ok((k, c));
        }
        if let Some((k, c)) = self
            .datasets
            .iter()
            .find(|(_, c)| c.aliases.iter().any(|a| a == name))
        {
            return Ok((k, c));
        }
        let names: Vec<&str> = self.datasets.keys().map(String::as_str).collect();
        let hint = crate::util::did_you_mean(name, names.iter().copied())
            .map(|n| format!(" (did you mean `{n}`?)"))
            .unwrap_or_default();
        Err(Error::msg(format!(
            "unknown dataset `{name}`{hint}; known: {} (add yours with --registry FILE.json)",
            names.join(", ")
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_resolve_and_users_extend() {
        let r = Registry::builtin();
        let (name, c) = r.get("rt1").unwrap();
        assert_eq!(name, "fractal20220817_data");
        assert_eq!(c.fps, Some(3.0));
        assert!(
            r.get("bridge_orig")
                .unwrap()
                .1
                .transform_spec()
                .unwrap()
                .drop_first
        );
        assert!(r.get("fractl").is_err());

        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("mine.json");
        std::fs::write(
            &p,
            r#"{"mine": {"format": "rlds", "image_key": "obs/rgb", "instruction_key": "lang",
                "fps": 10, "transform": {"action_keys": ["act"], "gripper": "invert"}}}"#,
        )
        .unwrap();
        let r = Registry::with_file(&p).unwrap();
        assert_eq!(r.get("mine").unwrap().1.image_key, "obs/rgb");
        std::fs::write(&p, r#"{"bad": {"format": "rlds", "image_key": "x", "instruction_key": "y", "fps": 1, "transform": "nope"}}"#).unwrap();
        assert!(Registry::with_file(&p).is_err());
    }

    #[test]
    fn proprio_specs() {
        let r = Registry::builtin();
        let spec = |n: &str| r.get(n).unwrap().1.proprio.clone();
        assert_eq!(
            spec("fractal").unwrap().0,
            vec![
                Some("observation/base_pose_tool_reached".to_string()),
                Some("observation/gripper_closed".to_string())
            ]
        );
        for n in ["bridge_orig", "bridge"] {
            assert_eq!(
                spec(n).unwrap().0,
                vec![
                    Some("observation/state[0:6]".to_string()),
                    None,
                    Some("observation/state[6:7]".to_string())
                ],
                "{n}"
            );
        }
        assert_eq!(
            spec("lerobot").unwrap().0,
            vec![Some("observation.state".to_string())]
        );
        assert!(spec("metaworld_demo").is_none());

        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("mine.json");
        let entry = |proprio: &str| {
            format!(
                r#"{{"mine": {{"format": "rlds", "image_key": "i", "instruction_key": "l", "fps": 1,
                    "transform": {{"action_keys": ["a"], "gripper": "absolute"}}, "proprio": {proprio}}}}}"#
            )
        };
        std::fs::write(&p, entry(r#"["s[0:3]", null, "g"]"#)).unwrap();
        let got = Registry::with_file(&p)
            .unwrap()
            .get("mine")
            .unwrap()
            .1
            .proprio
            .clone();
        assert_eq!(got.unwrap().entries().unwrap().len(), 3);
        std::fs::write(&p, entry(r#"["s[0:3"]"#)).unwrap();
        let e = Registry::with_file(&p).unwrap_err().to_string();
        assert!(e.contains("dataset `mine`") && e.contains("`s[0:3`"), "{e}");
        std::fs::write(&p, entry("7")).unwrap();
        assert!(Registry::with_file(&p).is_err());
    }
}
