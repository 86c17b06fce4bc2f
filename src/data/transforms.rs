//! OXE standardisation to the 7-D action `[dx, dy, dz, droll, dpitch, dyaw, gripper]`
//! (gripper 1 = open, 0 = closed), as OpenVLA `prismatic/vla/datasets/rlds/oxe/transforms.py`
//! and Octo `octo/data/oxe/oxe_standardization_transforms.py` do it.
//!
//! A transform is data ([`TransformSpec`]), so users describe their own datasets in the JSON
//! registry; the named OXE presets expand to specs. The canonical order is translation-first
//! (every OXE pipeline); [`ActionOrder::RotationFirst`] (the paper's wording) swaps the first
//! two triples after standardisation.

use super::rlds::{Episode, Values};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// Action dimensionality after standardisation.
pub const ACTION_DIM: usize = 7;
/// Index of the gripper in the 7-D action (last in both orders).
pub const GRIPPER_DIM: usize = 6;

/// How the raw gripper value becomes an absolute open(1)/closed(0) command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GripperMode {
    /// Already absolute, 1 = open.
    Absolute,
    /// Absolute with 1 = closed: `1 - g`.
    Invert,
    /// Relative +1 close / -1 open / 0 hold (RT-1): `rel2abs_gripper_actions`.
    Rel2Abs,
    /// Continuous in [0,1]: `binarize_gripper_actions` (> 0.95 open, < 0.05 closed, in-between
    /// takes the next saturated value).
    Binarize,
}

/// A dataset's standardisation, as data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformSpec {
    /// Step keys concatenated into `[xyz(3), rpy(3), gripper(1)]`, e.g.
    /// `["action/world_vector", "action/rotation_delta", "action/gripper_closedness_action"]`
    /// or `["action"]` for a flat 7-vector. Bool keys become 0/1.
    pub action_keys: Vec<String>,
    pub gripper: GripperMode,
    /// Drop the first step (Bridge's first action is all zeros).
    #[serde(default)]
    pub drop_first: bool,
    /// Replace dims 0-5 with `state[t+1,:6] - state[t,:6]` and drop the last step
    /// (`relabel_bridge_actions`); the key of the 7-D state.
    #[serde(default)]
    pub relabel_from_state: Option<String>,
}

impl TransformSpec {
    /// The named OXE presets (`rt1`, `bridge_orig`, `bridge_oxe`).
    pub fn preset(name: &str) -> Option<Self> {
        let keys = |k: &[&str]| k.iter().map(|s| s.to_string()).collect();
        Some(match name {
            // rt1_dataset_transform
            "rt1" => TransformSpec {
                action_keys: keys(&[
                    "action/world_vector",
                    "action/rotation_delta",
                    "action/gripper_closedness_action",
                ]),
                gripper: GripperMode::Rel2Abs,
                drop_first: false,
                relabel_from_state: None,
            },
            // bridge_orig_dataset_transform
            "bridge_orig" => TransformSpec {
                action_keys: keys(&["action"]),
                gripper: GripperMode::Binarize,
                drop_first: true,
                relabel_from_state: Some("observation/state".into()),
            },
            // bridge_oxe_dataset_transform
            "bridge_oxe" => TransformSpec {
                action_keys: keys(&[
                    "action/world_vector",
                    "action/rotation_delta",
                    "action/open_gripper",
                ]),
                gripper: GripperMode::Absolute,
                drop_first: true,
                relabel_from_state: Some("observation/state".into()),
            },
            _ => return None,
        })
    }
}

/// Order of the two triples in the 7-D action handed to the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionOrder {
    /// `[xyz, rpy, gripper]`: OpenVLA/Octo and (by inference) the released VideoVLA pipeline.
    #[default]
    TranslationFirst,
    /// `[rpy, xyz, gripper]`: the order the paper's text states.
    RotationFirst,
}

impl ActionOrder {
    /// Reorders a translation-first action in place.
    pub fn apply(self, a: &mut [f32; ACTION_DIM]) {
        if self == ActionOrder::RotationFirst {
            let (t, r) = a.split_at_mut(3);
            t.swap_with_slice(&mut r[..3]);
        }
    }
}

/// `rel2abs_gripper_actions` (OpenVLA data_utils): thresholds ±0.1, carry the last command,
/// start as the opposite of the first command (open if none).
pub fn rel2abs_gripper(raw: &[f32]) -> Vec<f32> {
    const THRESH: f32 = 0.1;
    // +1 = open, -1 = close, 0 = no change.
    let th: Vec<i32> = raw
        .iter()
        .map(|&a| {
            if a < -THRESH {
                1
            } else if a > THRESH {
                -1
            } else {
                0
            }
        })
        .collect();
    let first = th.iter().copied().find(|&x| x != 0).unwrap_or(0);
    let mut carry = if first == 0 { 1 } else { -first };
    th.iter()
        .map(|&x| {
            if x != 0 {
                carry = x;
            }
            carry as f32 / 2.0 + 0.5
        })
        .collect()
}

/// `binarize_gripper_actions`: a reverse scan seeded with the raw last value.
pub fn binarize_gripper(raw: &[f32]) -> Vec<f32> {
    const OPEN: f32 = 0.95;
    const CLOSED: f32 = 0.05;
    let mut out = vec![0f32; raw.len()];
    let Some(&last) = raw.last() else { return out };
    let mut carry = last;
    for i in (0..raw.len()).rev() {
        let a = raw[i];
        if a > OPEN {
            carry = 1.0;
        } else if a < CLOSED {
            carry = 0.0;
        }
        out[i] = carry;
    }
    out
}

/// A standardised episode: one 7-D action per kept step and the raw step it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct StdEpisode {
    /// Translation-first 7-D actions.
    pub actions: Vec<[f32; ACTION_DIM]>,
    /// For each kept step, its index in the raw episode (frames are looked up through it).
    pub source_steps: Vec<usize>,
}

fn floats(ep: &Episode, key: &str) -> Result<(usize, Vec<f32>)> {
    ep.step(key)?
        .as_f32()
        .ok_or_else(|| Error::msg(format!("step key `{key}` is not numeric")))
}

/// Applies `spec` to a raw episode.
pub fn standardize(ep: &Episode, spec: &TransformSpec) -> Result<StdEpisode> {
    let t = ep.num_steps;
    let mut cols: Vec<Vec<f32>> = (0..ACTION_DIM).map(|_| Vec::with_capacity(t)).collect();
    let mut d = 0;
    for key in &spec.action_keys {
        let (w, v) = floats(ep, key)?;
        if d + w > ACTION_DIM || v.len() != w * t {
            return Err(Error::msg(format!(
                "action keys {:?} do not give {ACTION_DIM} dims per step (`{key}` has {w} per step, {} values for {t} steps)",
                spec.action_keys,
                v.len()
            )));
        }
        for s in 0..t {
            for j in 0..w {
                cols[d + j].push(v[s * w + j]);
            }
        }
        d += w;
    }
    if d != ACTION_DIM {
        return Err(Error::msg(format!(
            "action keys {:?} give {d} dims, need {ACTION_DIM}",
            spec.action_keys
        )));
    }
    let mut steps: Vec<usize> = (0..t).collect();
    if spec.drop_first && t > 0 {
        steps.remove(0);
        for c in &mut cols {
            c.remove(0);
        }
    }
    let g = &cols[GRIPPER_DIM];
    cols[GRIPPER_DIM] = match spec.gripper {
        GripperMode::Absolute => g.clone(),
        GripperMode::Invert => g.iter().map(|x| 1.0 - x).collect(),
        GripperMode::Rel2Abs => rel2abs_gripper(g),
        GripperMode::Binarize => binarize_gripper(g),
    };
    if let Some(sk) = &spec.relabel_from_state {
        let (w, state) = floats(ep, sk)?;
        if w < 6 {
            return Err(Error::msg(format!(
                "state key `{sk}` has {w} dims, need >= 6"
            )));
        }
        let n = steps.len();
        for (i, pair) in steps.windows(2).enumerate() {
            let (a, b) = (pair[0], pair[1]);
            for (j, col) in cols.iter_mut().enumerate().take(6) {
                col[i] = state[b * w + j] - state[a * w + j];
            }
        }
        if n > 0 {
            steps.pop();
            for c in &mut cols {
                c.pop();
            }
        }
    }
    let actions = (0..steps.len())
        .map(|i| std::array::from_fn(|j| cols[j][i]))
        .collect();
    Ok(StdEpisode {
        actions,
        source_steps: steps,
    })
}

/// The instruction of step `s` (or the episode-level one) under `key`.
pub fn instruction(ep: &Episode, key: &str, s: usize) -> Result<String> {
    match ep.steps.get(key).or_else(|| ep.meta.get(key)) {
        Some(Values::Text(t)) => Ok(t.get(s).or(t.first()).cloned().unwrap_or_default()),
        Some(_) => Err(Error::msg(format!("instruction key `{key}` is not text"))),
        None => Err(ep
            .step(key)
            .err()
            .unwrap_or_else(|| Error::msg(key.to_string()))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rel2abs_follows_openvla() {
        // No command: open throughout.
        assert_eq!(rel2abs_gripper(&[0.0, 0.05, -0.05]), vec![1.0, 1.0, 1.0]);
        // First command "close" (+1): starts open, closes, then reopens on -1.
        assert_eq!(
            rel2abs_gripper(&[0.0, 1.0, 0.0, -1.0, 0.0]),
            vec![1.0, 0.0, 0.0, 1.0, 1.0]
        );
        // First command "open": starts closed.
        assert_eq!(rel2abs_gripper(&[0.0, -0.5, 0.0]), vec![0.0, 1.0, 1.0]);
    }

    #[test]
    fn binarize_takes_next_saturated_value() {
        assert_eq!(
            binarize_gripper(&[1.0, 0.5, 0.02, 0.6, 0.99]),
            vec![1.0, 0.0, 0.0, 1.0, 1.0]
        );
        // A trailing in-between value is kept raw (the scan's initial carry).
        assert_eq!(binarize_gripper(&[0.0, 0.5]), vec![0.0, 0.5]);
    }

    #[test]
    fn rotation_first_swaps_triples() {
        let mut a = [1., 2., 3., 4., 5., 6., 7.];
        ActionOrder::RotationFirst.apply(&mut a);
        assert_eq!(a, [4., 5., 6., 1., 2., 3., 7.]);
    }
}
