//! Per-robot post-processing: a predicted 7-D action `[dx, dy, dz, roll, pitch, yaw, gripper]`
//! (translation first, unnormalised, gripper 1 = open) -> the action SimplerEnv's ManiSkill2
//! controllers take, `[world_vector(3), rot_axangle(3), gripper(1)]`, as the SimplerEnv policy
//! wrappers build it:
//!
//! - rotation: `transforms3d.euler.euler2axangle(roll, pitch, yaw)` (static `sxyz` axes), axis x
//!   angle, times `action_scale`; translation times `action_scale` (SimplerEnv
//!   `simpler_env/policies/openvla/openvla_model.py` `OpenVLAInference.step`, CogACT
//!   `sim_cogact/cogact_policy.py` `CogACTInference.step`);
//! - Google robot gripper: *relative* (`previous_open - current_open`) and *sticky* (a change
//!   over 0.5 is repeated for `sticky_gripper_num_repeat` steps). Two variants exist upstream:
//!   SimplerEnv's Octo/OpenVLA wrappers (15 repeats, `previous_gripper_action` updated every step)
//!   and CogACT's (10 repeats, `previous_gripper_action` updated only when the sticky action
//!   fires: "fix a bug in the SIMPLER code here");
//! - WidowX gripper: binarised, `2 * (open > 0.5) - 1` (+1 open, -1 close);
//! - `terminate_episode` is always 0 (none of those wrappers predicts termination).

use crate::{Error, Result};

/// Repeats of a sticky Google-robot gripper action in SimplerEnv's Octo/OpenVLA wrappers.
pub const SIMPLER_STICKY_REPEAT: usize = 15;
/// Repeats in CogACT's `CogACTInference` (`policy_setup == "google_robot"`).
pub const COGACT_STICKY_REPEAT: usize = 10;
/// A relative gripper change larger than this starts a sticky action (both wrappers).
pub const STICKY_THRESHOLD: f64 = 0.5;
/// WidowX: open when the predicted open value exceeds this (both wrappers).
pub const WIDOWX_OPEN_THRESHOLD: f64 = 0.5;
/// CogACT's default ensemble windows (`action_ensemble_horizon`): 2 for the Google robot, 7 for
/// WidowX ("to fix the window size of motion scale between each frame").
pub const COGACT_ENSEMBLE_HORIZON_GOOGLE: usize = 2;
pub const COGACT_ENSEMBLE_HORIZON_WIDOWX: usize = 7;

/// Which robot's conventions the server post-processes actions for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Robot {
    /// SimplerEnv `policy_setup="google_robot"` (RT-1 / fractal).
    GoogleRobot,
    /// SimplerEnv `policy_setup="widowx_bridge"` (Bridge).
    WidowX,
    /// No conversion: the processed action is the unnormalised action.
    #[default]
    None,
}

impl Robot {
    pub fn name(self) -> &'static str {
        match self {
            Robot::GoogleRobot => "google_robot",
            Robot::WidowX => "widowx",
            Robot::None => "none",
        }
    }

    /// CogACT's default adaptive-ensemble window for this robot (None: no default).
    pub fn default_ensemble_horizon(self) -> Option<usize> {
        match self {
            Robot::GoogleRobot => Some(COGACT_ENSEMBLE_HORIZON_GOOGLE),
            Robot::WidowX => Some(COGACT_ENSEMBLE_HORIZON_WIDOWX),
            Robot::None => None,
        }
    }
}

impl std::str::FromStr for Robot {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "google_robot" | "google" | "fractal" => Ok(Robot::GoogleRobot),
            "widowx" | "widowx_bridge" | "bridge" => Ok(Robot::WidowX),
            "none" => Ok(Robot::None),
            _ => Err(Error::msg(format!(
                "unknown robot `{s}`: expected google_robot, widowx or none"
            ))),
        }
    }
}

/// Which upstream sticky-gripper logic to mirror for the Google robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StickyStyle {
    /// SimplerEnv's Octo / OpenVLA wrappers: previous gripper updated every step.
    #[default]
    Simpler,
    /// CogACT's wrapper: previous gripper updated only when a sticky action fires.
    CogAct,
}

impl StickyStyle {
    pub fn default_repeat(self) -> usize {
        match self {
            StickyStyle::Simpler => SIMPLER_STICKY_REPEAT,
            StickyStyle::CogAct => COGACT_STICKY_REPEAT,
        }
    }
}

impl std::str::FromStr for StickyStyle {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "simpler" | "openvla" | "octo" => Ok(StickyStyle::Simpler),
            "cogact" => Ok(StickyStyle::CogAct),
            _ => Err(Error::msg(format!(
                "unknown sticky-gripper style `{s}`: expected simpler or cogact"
            ))),
        }
    }
}

/// Post-processing settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotConfig {
    pub robot: Robot,
    pub sticky: StickyStyle,
    /// `sticky_gripper_num_repeat` (Google robot only).
    pub sticky_repeat: usize,
    /// `action_scale` (multiplies translation and axis-angle rotation).
    pub action_scale: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self::new(Robot::None, StickyStyle::Simpler, None, 1.0)
    }
}

impl RobotConfig {
    /// `repeat: None` = the style's upstream default (15 SimplerEnv, 10 CogACT).
    pub fn new(
        robot: Robot,
        sticky: StickyStyle,
        repeat: Option<usize>,
        action_scale: f64,
    ) -> Self {
        Self {
            robot,
            sticky,
            sticky_repeat: repeat.unwrap_or_else(|| sticky.default_repeat()),
            action_scale,
        }
    }
}

/// The wrappers' per-episode gripper state (`previous_gripper_action`, `sticky_action_is_on`,
/// `gripper_action_repeat`, `sticky_gripper_action`), reset at every episode.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotState {
    pub previous_gripper: Option<f64>,
    pub sticky_on: bool,
    pub repeat: usize,
    pub sticky_action: f64,
}

/// One processed action, SimplerEnv's `action` dict.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotAction {
    pub world_vector: [f64; 3],
    /// Axis-angle rotation (rotation vector); for [`Robot::None`] the unconverted rpy.
    pub rot_axangle: [f64; 3],
    pub gripper: f64,
    pub terminate_episode: f64,
}

impl RobotAction {
    /// `[world_vector, rot_axangle, gripper]`, the vector `env.step` takes.
    pub fn to_vec(&self) -> Vec<f32> {
        let mut v: Vec<f32> = self.world_vector.iter().map(|&x| x as f32).collect();
        v.extend(self.rot_axangle.iter().map(|&x| x as f32));
        v.push(self.gripper as f32);
        v
    }
}

/// transforms3d `euler.euler2quat(ai, aj, ak, axes="sxyz")`: `[w, x, y, z]`.
pub fn euler2quat_sxyz(ai: f64, aj: f64, ak: f64) -> [f64; 4] {
    let (ai, aj, ak) = (ai / 2.0, aj / 2.0, ak / 2.0);
    let (ci, si) = (ai.cos(), ai.sin());
    let (cj, sj) = (aj.cos(), aj.sin());
    let (ck, sk) = (ak.cos(), ak.sin());
    let (cc, cs, sc, ss) = (ci * ck, ci * sk, si * ck, si * sk);
    // sxyz: firstaxis 0, parity 0, no repetition, static frame -> i, j, k = 1, 2, 3.
    [
        cj * cc + sj * ss,
        cj * sc - sj * cs,
        cj * ss + sj * cc,
        cj * cs - sj * sc,
    ]
}

/// transforms3d `quaternions.quat2axangle(quat)`: (unit axis, angle). Identity (or a near-zero
/// quaternion) gives axis `[1, 0, 0]`, angle 0; the angle is `2 acos(w)` in `[0, 2π]`, not
/// canonicalised to `[0, π]` (as upstream).
pub fn quat2axangle(q: [f64; 4]) -> ([f64; 3], f64) {
    let [mut w, mut x, mut y, mut z] = q;
    let nq = w * w + x * x + y * y + z * z;
    if !nq.is_finite() {
        return ([1.0, 0.0, 0.0], f64::NAN);
    }
    // transforms3d: identity_thresh = np.finfo(float).eps * 3; `Nq < _FLOAT_EPS ** 2`.
    let eps = f64::EPSILON;
    let identity_thresh = eps * 3.0;
    if nq < eps * eps {
        return ([1.0, 0.0, 0.0], 0.0);
    }
    if nq != 1.0 {
        let s = nq.sqrt();
        (w, x, y, z) = (w / s, x / s, y / s, z / s);
    }
    let len2 = x * x + y * y + z * z;
    if len2 < identity_thresh * identity_thresh {
        return ([1.0, 0.0, 0.0], 0.0);
    }
    let theta = 2.0 * w.clamp(-1.0, 1.0).acos();
    let n = len2.sqrt();
    ([x / n, y / n, z / n], theta)
}

/// transforms3d `euler.euler2axangle(roll, pitch, yaw)` (axes `sxyz`) as a rotation vector
/// (axis x angle), what the SimplerEnv wrappers send as `rot_axangle`.
pub fn euler_to_rotvec(roll: f64, pitch: f64, yaw: f64) -> [f64; 3] {
    let (axis, angle) = quat2axangle(euler2quat_sxyz(roll, pitch, yaw));
    [axis[0] * angle, axis[1] * angle, axis[2] * angle]
}

/// Processes one translation-first action, advancing the episode's gripper state.
pub fn process(cfg: &RobotConfig, st: &mut RobotState, a: &[f32]) -> Result<RobotAction> {
    if a.len() != 7 {
        return Err(Error::msg(format!(
            "robot post-processing needs 7-D actions [xyz, rpy, gripper], found {} dimensions",
            a.len()
        )));
    }
    let a: Vec<f64> = a.iter().map(|&x| x as f64).collect();
    let s = cfg.action_scale;
    let world_vector = [a[0] * s, a[1] * s, a[2] * s];
    let open = a[6];
    let (rot_axangle, gripper) = match cfg.robot {
        Robot::None => ([a[3] * s, a[4] * s, a[5] * s], open),
        Robot::WidowX => {
            let r = euler_to_rotvec(a[3], a[4], a[5]);
            let g = if open > WIDOWX_OPEN_THRESHOLD {
                1.0
            } else {
                -1.0
            };
            ([r[0] * s, r[1] * s, r[2] * s], g)
        }
        Robot::GoogleRobot => {
            let r = euler_to_rotvec(a[3], a[4], a[5]);
            (
                [r[0] * s, r[1] * s, r[2] * s],
                sticky_gripper(cfg, st, open),
            )
        }
    };
    Ok(RobotAction {
        world_vector,
        rot_axangle,
        gripper,
        terminate_episode: 0.0,
    })
}

/// The Google robot's relative + sticky gripper, line for line as the two upstream wrappers.
fn sticky_gripper(cfg: &RobotConfig, st: &mut RobotState, current: f64) -> f64 {
    let mut relative = match st.previous_gripper {
        None => {
            if cfg.sticky == StickyStyle::CogAct {
                st.previous_gripper = Some(current);
            }
            0.0
        }
        Some(p) => p - current,
    };
    if cfg.sticky == StickyStyle::Simpler {
        st.previous_gripper = Some(current);
    }
    if relative.abs() > STICKY_THRESHOLD && !st.sticky_on {
        st.sticky_on = true;
        st.sticky_action = relative;
        if cfg.sticky == StickyStyle::CogAct {
            st.previous_gripper = Some(current);
        }
    }
    if st.sticky_on {
        st.repeat += 1;
        relative = st.sticky_action;
    }
    if st.repeat == cfg.sticky_repeat {
        st.sticky_on = false;
        st.repeat = 0;
        st.sticky_action = 0.0;
    }
    relative
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn euler_to_rotvec_hand_checked() {
        // A pure rotation about one axis is that axis times the angle.
        assert!(close(
            &euler_to_rotvec(0.3, 0.0, 0.0),
            &[0.3, 0.0, 0.0],
            1e-12
        ));
        assert!(close(
            &euler_to_rotvec(0.0, -0.2, 0.0),
            &[0.0, -0.2, 0.0],
            1e-12
        ));
        assert!(close(
            &euler_to_rotvec(0.0, 0.0, 1.1),
            &[0.0, 0.0, 1.1],
            1e-12
        ));
        // Identity -> zero vector (axis [1,0,0], angle 0 upstream).
        assert_eq!(euler_to_rotvec(0.0, 0.0, 0.0), [0.0, 0.0, 0.0]);
        // Small angles: rotvec ≈ rpy to second order.
        let r = euler_to_rotvec(0.01, 0.02, -0.015);
        assert!(close(&r, &[0.01, 0.02, -0.015], 5e-4), "{r:?}");
        // roll = pitch = yaw = π/2 (sxyz) is a rotation of π/2 about y: rotvec [0, π/2, 0].
        let h = std::f64::consts::FRAC_PI_2;
        let r = euler_to_rotvec(h, h, h);
        assert!(close(&r, &[0.0, h, 0.0], 1e-12), "{r:?}");
    }

    fn google(style: StickyStyle) -> RobotConfig {
        RobotConfig::new(Robot::GoogleRobot, style, None, 1.0)
    }

    fn grippers(cfg: &RobotConfig, opens: &[f32]) -> Vec<f64> {
        let mut st = RobotState::default();
        opens
            .iter()
            .map(|&g| {
                process(cfg, &mut st, &[0., 0., 0., 0., 0., 0., g])
                    .unwrap()
                    .gripper
            })
            .collect()
    }

    #[test]
    fn google_sticky_gripper_simpler() {
        // open, open, close (rel 1.0 -> sticky for 15 steps), stays closed, reopens.
        let cfg = RobotConfig::new(Robot::GoogleRobot, StickyStyle::Simpler, Some(3), 1.0);
        let g = grippers(&cfg, &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]);
        assert_eq!(g, [0.0, 0.0, 1.0, 1.0, 1.0, 0.0, -1.0, -1.0]);
        assert_eq!(google(StickyStyle::Simpler).sticky_repeat, 15);
    }

    #[test]
    fn google_sticky_gripper_cogact() {
        // CogACT keeps the first gripper value as `previous` until a sticky fires, so a slow
        // drift 1.0 -> 0.45 fires once it exceeds 0.5 in total (SimplerEnv's never does).
        let cfg = RobotConfig::new(Robot::GoogleRobot, StickyStyle::CogAct, Some(2), 1.0);
        let g = grippers(&cfg, &[1.0, 0.8, 0.6, 0.45, 0.45, 0.45]);
        assert!(close(&g[..3], &[0.0, 0.2, 0.4], 1e-6), "{g:?}");
        assert!(
            (g[3] - 0.55).abs() < 1e-6 && (g[4] - 0.55).abs() < 1e-6,
            "{g:?}"
        );
        // After 2 repeats: previous = 0.45, relative 0 again.
        assert_eq!(g[5], 0.0);
        let simpler = RobotConfig::new(Robot::GoogleRobot, StickyStyle::Simpler, Some(2), 1.0);
        let s = grippers(&simpler, &[1.0, 0.8, 0.6, 0.45, 0.45, 0.45]);
        assert!(s.iter().all(|x| x.abs() < 0.5), "{s:?}");
        assert_eq!(google(StickyStyle::CogAct).sticky_repeat, 10);
    }

    #[test]
    fn widowx_binarises_and_scales() {
        let cfg = RobotConfig::new(Robot::WidowX, StickyStyle::Simpler, None, 2.0);
        let mut st = RobotState::default();
        let a = process(&cfg, &mut st, &[0.1, -0.2, 0.3, 0.0, 0.0, 0.25, 0.51]).unwrap();
        assert!(close(&a.world_vector, &[0.2, -0.4, 0.6], 1e-7));
        assert!(close(&a.rot_axangle, &[0.0, 0.0, 0.5], 1e-7));
        assert_eq!((a.gripper, a.terminate_episode), (1.0, 0.0));
        let a = process(&cfg, &mut st, &[0.0; 7]).unwrap();
        assert_eq!(a.gripper, -1.0);
        assert_eq!(a.to_vec().len(), 7);
        assert!(process(&cfg, &mut st, &[0.0; 6]).is_err());
        let none = RobotConfig::default();
        let a = process(&none, &mut st, &[1., 2., 3., 4., 5., 6., 0.7]).unwrap();
        assert_eq!(a.to_vec(), vec![1., 2., 3., 4., 5., 6., 0.7]);
    }

    #[test]
    fn robot_names_parse() {
        for (s, r) in [
            ("google_robot", Robot::GoogleRobot),
            ("WidowX", Robot::WidowX),
            ("bridge", Robot::WidowX),
            ("none", Robot::None),
        ] {
            assert_eq!(s.parse::<Robot>().unwrap(), r);
        }
        assert!("franka".parse::<Robot>().is_err());
        assert_eq!(
            "cogact".parse::<StickyStyle>().unwrap(),
            StickyStyle::CogAct
        );
    }
}
