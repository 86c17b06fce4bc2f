//! Proprioceptive state ("proprio") per standardised step, as OpenVLA builds
//! `observation["proprio"]` in `make_dataset_from_rlds` (`prismatic/vla/datasets/rlds/dataset.py`):
//! the dataset's `state_obs_keys` concatenated per step (cast to f32), one zero of padding for
//! each `None` entry. OpenVLA reads the keys *after* its standardisation transform, which adds
//! derived keys (`bridge_orig_dataset_transform`: `EEF_state = state[:, :6]`,
//! `gripper_state = state[:, -1:]`); here an entry names a raw step key with an optional slice
//! (`observation/state[0:6]`) instead, so no transform code is needed per dataset.
//!
//! Rows are taken at the standardised episode's `source_steps`, so they align with the actions
//! (bridge drops the first and the last step for both, as OpenVLA's transform truncates the whole
//! trajectory, observations included).

use super::rlds::Episode;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// Width of a padding entry (OpenVLA: `tf.zeros((traj_len, 1))` per `None`).
const PAD_DIMS: usize = 1;

/// One parsed entry of a [`ProprioSpec`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ProprioEntry {
    /// A per-step numeric key (flattened row-major; bools as 0/1), optionally sliced to the dims
    /// `[start, end)`; negative bounds count from the end as in Python, but out-of-range bounds
    /// are errors rather than clamped.
    Key {
        key: String,
        start: Option<i64>,
        end: Option<i64>,
    },
    /// One zero dimension (OpenVLA's `None` in `state_obs_keys`).
    Pad,
}

/// The `proprio` field of a registry entry: a JSON list whose items are a step key
/// (`"observation/gripper_closed"`), a sliced step key (`"observation/state[0:6]"`, also
/// `[a:]`, `[:b]`, negative bounds) or `null` (one zero-padded dimension), concatenated in order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ProprioSpec(pub Vec<Option<String>>);

/// Proprio rows of one episode: `data.len() == rows * dim`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct ProprioRows {
    pub dim: usize,
    pub data: Vec<f32>,
}

impl ProprioRows {
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

fn parse_bound(s: &str, entry: &str) -> Result<Option<i64>> {
    let s = s.trim();
    if s.is_empty() {
        return Ok(None);
    }
    s.parse::<i64>().map(Some).map_err(|_| {
        Error::msg(format!(
            "proprio entry `{entry}`: slice bound `{s}` is not an integer"
        ))
    })
}

/// Parses `key`, `key[a:b]`, `key[a:]`, `key[:b]`.
pub fn parse_entry(s: &str) -> Result<ProprioEntry> {
    let bad = |why: &str| {
        Error::msg(format!(
            "proprio entry `{s}`: {why} (expected `key`, `key[a:b]`, `key[a:]`, `key[:b]` or null)"
        ))
    };
    let (key, slice) = match s.find('[') {
        None => (s, None),
        Some(open) => {
            let inner = s[open + 1..]
                .strip_suffix(']')
                .ok_or_else(|| bad("a slice must end the entry with `]`"))?;
            (&s[..open], Some(inner))
        }
    };
    if key.trim().is_empty() {
        return Err(bad("empty key"));
    }
    if key.contains(']') {
        return Err(bad("unbalanced `]`"));
    }
    let (start, end) = match slice {
        None => (None, None),
        Some(inner) => {
            let (a, b) = inner
                .split_once(':')
                .ok_or_else(|| bad("a slice needs `:` (one dim `i` is `[i:i+1]`)"))?;
            if b.contains(':') || b.contains('[') {
                return Err(bad("only one `[a:b]` slice, without a step"));
            }
            (parse_bound(a, s)?, parse_bound(b, s)?)
        }
    };
    Ok(ProprioEntry::Key {
        key: key.to_string(),
        start,
        end,
    })
}

/// Resolves Python-style slice bounds on a key of `width` dims; `[start, end)` must be a
/// non-empty range inside `0..width`.
fn resolve(
    start: Option<i64>,
    end: Option<i64>,
    width: usize,
    entry: &str,
) -> Result<(usize, usize)> {
    let w = width as i64;
    let abs = |x: i64| if x < 0 { w + x } else { x };
    let (a, b) = (start.map_or(0, abs), end.map_or(w, abs));
    if a < 0 || b > w || a >= b {
        return Err(Error::msg(format!(
            "proprio entry `{entry}`: the key has {width} dims per step, so the slice selects dims \
             [{a}, {b}), which is not a non-empty range inside 0..{width}"
        )));
    }
    Ok((a as usize, b as usize))
}

/// One entry resolved on an episode: the key's flat values with their width (`None`: padding)
/// and the dims `[start, end)` taken from each step.
struct Part {
    values: Option<(usize, Vec<f32>)>,
    start: usize,
    end: usize,
}

impl ProprioSpec {
    /// The parsed entries (a malformed entry is an error naming it).
    pub fn entries(&self) -> Result<Vec<ProprioEntry>> {
        self.0
            .iter()
            .map(|e| match e {
                None => Ok(ProprioEntry::Pad),
                Some(s) => parse_entry(s),
            })
            .collect()
    }

    /// Proprio rows of `ep` at the raw steps `steps` (a standardised episode's `source_steps`).
    /// A missing or non-numeric key, a key whose values do not split into the episode's steps,
    /// or a slice outside the key's width is an error naming the entry and both widths.
    pub fn rows(&self, ep: &Episode, steps: &[usize]) -> Result<ProprioRows> {
        let t = ep.num_steps;
        if let Some(&s) = steps.iter().find(|&&s| s >= t) {
            return Err(Error::msg(format!(
                "proprio: step {s} is outside the episode's {t} steps"
            )));
        }
        let mut parts: Vec<Part> = Vec::new();
        for (entry, raw) in self.entries()?.into_iter().zip(&self.0) {
            match entry {
                ProprioEntry::Pad => parts.push(Part {
                    values: None,
                    start: 0,
                    end: PAD_DIMS,
                }),
                ProprioEntry::Key { key, start, end } => {
                    let name = raw.as_deref().unwrap_or_default();
                    let v = ep
                        .step(&key)
                        .map_err(|e| Error::msg(format!("proprio entry `{name}`: {e}")))?;
                    let (w, data) = v.as_f32().ok_or_else(|| {
                        Error::msg(format!(
                            "proprio entry `{name}`: step key `{key}` is not numeric"
                        ))
                    })?;
                    if w == 0 || data.len() != w * t {
                        return Err(Error::msg(format!(
                            "proprio entry `{name}`: step key `{key}` holds {} values, expected \
                             {t} steps x {w} dims",
                            data.len()
                        )));
                    }
                    let (a, b) = resolve(start, end, w, name)?;
                    parts.push(Part {
                        values: Some((w, data)),
                        start: a,
                        end: b,
                    });
                }
            }
        }
        let dim: usize = parts.iter().map(|p| p.end - p.start).sum();
        let mut data = Vec::with_capacity(dim * steps.len());
        for &s in steps {
            for p in &parts {
                match &p.values {
                    None => data.extend(std::iter::repeat_n(0.0f32, p.end - p.start)),
                    Some((w, v)) => data.extend_from_slice(&v[s * w + p.start..s * w + p.end]),
                }
            }
        }
        Ok(ProprioRows { dim, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::rlds::Values;
    use std::collections::BTreeMap;

    fn key(k: &str, start: Option<i64>, end: Option<i64>) -> ProprioEntry {
        ProprioEntry::Key {
            key: k.into(),
            start,
            end,
        }
    }

    #[test]
    fn parses_keys_and_slices() {
        assert_eq!(
            parse_entry("observation.state").unwrap(),
            key("observation.state", None, None)
        );
        assert_eq!(
            parse_entry("observation/state[0:6]").unwrap(),
            key("observation/state", Some(0), Some(6))
        );
        assert_eq!(parse_entry("s[-1:]").unwrap(), key("s", Some(-1), None));
        assert_eq!(parse_entry("s[:3]").unwrap(), key("s", None, Some(3)));
        for bad in [
            "", "[0:1]", "s[0:1", "s[3]", "s[a:2]", "s[0:1:2]", "s[0:1]x", "s]",
        ] {
            let e = parse_entry(bad).unwrap_err().to_string();
            assert!(e.contains("proprio entry"), "{bad}: {e}");
        }
    }

    fn episode() -> Episode {
        // 4 steps: a 7-D state (value 10*t + d) and a bool flag.
        let state: Vec<f32> = (0..4)
            .flat_map(|t| (0..7).map(move |d| (10 * t + d) as f32))
            .collect();
        let mut steps = BTreeMap::new();
        steps.insert(
            "observation/state".to_string(),
            Values::F32 {
                shape: vec![7],
                data: state,
            },
        );
        steps.insert(
            "flag".to_string(),
            Values::Bool {
                shape: vec![],
                data: vec![true, false, true, false],
            },
        );
        steps.insert("text".to_string(), Values::Text(vec!["a".into(); 4]));
        Episode {
            num_steps: 4,
            steps,
            meta: BTreeMap::new(),
        }
    }

    #[test]
    fn bridge_layout_pads_and_aligns_with_source_steps() {
        let spec = ProprioSpec(vec![
            Some("observation/state[0:6]".into()),
            None,
            Some("observation/state[6:7]".into()),
            Some("flag".into()),
        ]);
        // bridge_orig keeps raw steps 1..T-1.
        let r = spec.rows(&episode(), &[1, 2]).unwrap();
        assert_eq!(r.dim, 9);
        assert_eq!(r.len(), 2);
        assert_eq!(
            r.row(0),
            &[10., 11., 12., 13., 14., 15., 0., 16., 0.],
            "state[1,:6], pad, state[1,6], flag[1]"
        );
        assert_eq!(r.row(1), &[20., 21., 22., 23., 24., 25., 0., 26., 1.]);
        // Negative bounds as Python's `state[:, -1:]`.
        let neg = ProprioSpec(vec![Some("observation/state[-1:]".into())]);
        assert_eq!(neg.rows(&episode(), &[3]).unwrap().data, vec![36.0]);
    }

    #[test]
    fn wrong_keys_widths_and_steps_are_errors() {
        let ep = episode();
        let err = |spec: Vec<Option<&str>>, steps: &[usize]| {
            ProprioSpec(spec.into_iter().map(|s| s.map(String::from)).collect())
                .rows(&ep, steps)
                .unwrap_err()
                .to_string()
        };
        let e = err(vec![Some("observation/stat")], &[0]);
        assert!(
            e.contains("`observation/stat`") && e.contains("did you mean"),
            "{e}"
        );
        let e = err(vec![Some("observation/state[0:8]")], &[0]);
        assert!(e.contains("7 dims per step") && e.contains("[0, 8)"), "{e}");
        let e = err(vec![Some("observation/state[5:2]")], &[0]);
        assert!(e.contains("[5, 2)"), "{e}");
        let e = err(vec![Some("text")], &[0]);
        assert!(e.contains("not numeric"), "{e}");
        // Steps past the episode (misaligned with the actions).
        let e = err(vec![Some("flag")], &[2, 4]);
        assert!(e.contains("step 4") && e.contains("4 steps"), "{e}");
        // A key whose values do not split into the steps.
        let mut short = episode();
        short.steps.insert(
            "observation/state".into(),
            Values::F32 {
                shape: vec![7],
                data: vec![0.0; 21],
            },
        );
        let e = ProprioSpec(vec![Some("observation/state".into())])
            .rows(&short, &[0])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("holds 21 values, expected 4 steps x 7 dims"),
            "{e}"
        );
    }
}
