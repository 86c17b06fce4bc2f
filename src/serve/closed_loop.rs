//! Closed-loop state for one client episode: action chunking, CogACT's adaptive temporal
//! ensemble and the per-robot post-processing of [`super::robot`].
//!
//! Three modes ([`LoopMode`]):
//! - **chunk** (default): every request is a new plan; the reply holds the whole K-action chunk
//!   and the client executes a prefix of it, then re-plans (the paper executes 3 of 6). The
//!   robot post-processing is stateful, so the server processes the whole chunk and, on the next
//!   request, keeps the gripper state after the `executed` actions the client reports (default:
//!   all K).
//! - **queue** (`--execute-first N`): the server answers every request with *one* action, taken
//!   from the first N actions of its current chunk, and re-plans only when they run out; the
//!   reply says whether it re-planned.
//! - **ensemble**: every request re-plans and the reply is one action, CogACT's adaptive
//!   ensemble of the current step's predictions from the last `horizon` chunks.
//!
//! A session resets (queue, ensemble history, gripper state, step counter) on an explicit
//! `reset`, on a new connection (a new [`Session`]) and when the instruction changes (as the
//! SimplerEnv wrappers reset when `task_description` changes).

use super::policy::PolicyReply;
use super::robot::{self, RobotConfig, RobotState};
use crate::data::transforms::ActionOrder;
use crate::{Error, Result};
use std::collections::VecDeque;

/// CogACT's default `adaptive_ensemble_alpha` (`CogACTInference.__init__`).
pub const COGACT_ENSEMBLE_ALPHA: f64 = 0.1;
/// The `+ 1e-7` of CogACT's cosine similarity denominator.
const COS_EPS: f64 = 1e-7;

/// CogACT's `AdaptiveEnsembler` (microsoft/CogACT `sim_cogact/adaptive_ensemble.py`,
/// b174a1b8): keeps the last `horizon` chunks; for the current step it stacks the prediction
/// each past chunk made for it (chunk of age i contributes its action i), weights them by
/// `exp(alpha * cos(prediction, newest prediction))`, normalised, and returns the weighted mean.
#[derive(Debug, Clone)]
pub struct AdaptiveEnsembler {
    horizon: usize,
    alpha: f64,
    history: VecDeque<Vec<Vec<f32>>>,
}

impl AdaptiveEnsembler {
    pub fn new(horizon: usize, alpha: f64) -> Self {
        Self {
            horizon: horizon.max(1),
            alpha,
            history: VecDeque::new(),
        }
    }

    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// `ensemble_action(cur_action)` for a `[K][D]` chunk (K must be at least the horizon).
    pub fn ensemble_action(&mut self, chunk: &[Vec<f32>]) -> Result<Vec<f32>> {
        if chunk.len() < self.horizon {
            return Err(Error::msg(format!(
                "adaptive ensemble over {} chunks needs chunks of at least {} actions, found {}",
                self.horizon,
                self.horizon,
                chunk.len()
            )));
        }
        // deque(maxlen=horizon).append
        if self.history.len() == self.horizon {
            self.history.pop_front();
        }
        self.history.push_back(chunk.to_vec());
        let n = self.history.len();
        // Oldest chunk first, its action n-1; the newest contributes its action 0.
        let preds: Vec<Vec<f64>> = self
            .history
            .iter()
            .enumerate()
            .map(|(j, c)| c[n - 1 - j].iter().map(|&x| x as f64).collect())
            .collect();
        let r = &preds[n - 1];
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let nr = norm(r);
        let w: Vec<f64> = preds
            .iter()
            .map(|p| {
                let dot: f64 = p.iter().zip(r).map(|(a, b)| a * b).sum();
                (self.alpha * dot / (norm(p) * nr + COS_EPS)).exp()
            })
            .collect();
        let total: f64 = w.iter().sum();
        let d = r.len();
        Ok((0..d)
            .map(|k| {
                preds
                    .iter()
                    .zip(&w)
                    .map(|(p, wi)| wi / total * p[k])
                    .sum::<f64>() as f32
            })
            .collect())
    }
}

/// How requests map to plans.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopMode {
    /// Reply with the whole chunk; re-plan every request.
    Chunk,
    /// Reply with one action from the first `execute_first` of the chunk; re-plan when empty.
    Queue { execute_first: usize },
    /// Re-plan every request; reply with CogACT's adaptive ensemble of the current step.
    Ensemble { horizon: usize, alpha: f64 },
}

impl LoopMode {
    pub fn name(&self) -> &'static str {
        match self {
            LoopMode::Chunk => "chunk",
            LoopMode::Queue { .. } => "queue",
            LoopMode::Ensemble { .. } => "ensemble",
        }
    }
}

/// Server-wide closed-loop settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoopConfig {
    pub mode: LoopMode,
    pub robot: RobotConfig,
}

impl Default for ClosedLoopConfig {
    fn default() -> Self {
        Self {
            mode: LoopMode::Chunk,
            robot: RobotConfig::default(),
        }
    }
}

impl ClosedLoopConfig {
    /// Checks the mode against the model's chunk length K.
    pub fn validate(&self, horizon: usize) -> Result<()> {
        match self.mode {
            LoopMode::Chunk => Ok(()),
            LoopMode::Queue { execute_first } if (1..=horizon).contains(&execute_first) => Ok(()),
            LoopMode::Queue { execute_first } => Err(Error::msg(format!(
                "--execute-first {execute_first}: must be in 1..={horizon} (the model predicts {horizon} actions per chunk)"
            ))),
            LoopMode::Ensemble { horizon: h, .. } if (1..=horizon).contains(&h) => Ok(()),
            LoopMode::Ensemble { horizon: h, .. } => Err(Error::msg(format!(
                "--ensemble-horizon {h}: must be in 1..={horizon} (chunk of age i contributes its action i, and chunks hold {horizon})"
            ))),
        }
    }

    /// The closed-loop part of the server metadata.
    pub fn metadata(&self) -> serde_json::Value {
        let mut m = serde_json::json!({
            "mode": self.mode.name(),
            "robot": self.robot.robot.name(),
            "action_scale": self.robot.action_scale,
        });
        match self.mode {
            LoopMode::Queue { execute_first } => m["execute_first"] = execute_first.into(),
            LoopMode::Ensemble { horizon, alpha } => {
                m["ensemble_horizon"] = horizon.into();
                m["ensemble_alpha"] = alpha.into();
            }
            LoopMode::Chunk => {}
        }
        if self.robot.robot == robot::Robot::GoogleRobot {
            m["sticky_gripper"] = match self.robot.sticky {
                robot::StickyStyle::Simpler => "simpler",
                robot::StickyStyle::CogAct => "cogact",
            }
            .into();
            m["sticky_repeat"] = self.robot.sticky_repeat.into();
        }
        m
    }
}

/// The closed-loop keys of one request.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepInput {
    pub instruction: String,
    /// Start a new episode before this step.
    pub reset: bool,
    /// Chunk mode: how many actions of the previous chunk the client executed (default all).
    pub executed: Option<usize>,
}

/// Whether the step needs a new chunk from the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plan {
    Infer,
    Queued,
}

/// What one request gets back.
#[derive(Debug, Clone)]
pub struct StepReply {
    pub mode: &'static str,
    /// A new chunk was inferred for this request.
    pub replanned: bool,
    /// This request started a new episode.
    pub reset: bool,
    /// Episode step index of the first action in `actions`.
    pub step: u64,
    /// Unnormalised actions to execute (`[K][7]` in chunk mode, one row otherwise).
    pub actions: Vec<Vec<f32>>,
    /// Post-processed `[world_vector, rot_axangle, gripper]` rows, one per row of `actions`.
    pub robot_actions: Vec<Vec<f32>>,
    /// The plan the actions come from (unnormalised `actions`, model `raw_actions`, timing).
    pub chunk: PolicyReply,
    /// Queue mode: actions left before the next re-plan.
    pub queued: usize,
}

/// One episode's closed-loop state.
#[derive(Debug, Clone)]
pub struct Session {
    cfg: ClosedLoopConfig,
    robot: RobotState,
    queue: VecDeque<Vec<f32>>,
    ensembler: AdaptiveEnsembler,
    chunk: Option<PolicyReply>,
    /// Chunk mode: gripper state after each action of the last returned chunk.
    pending: Vec<RobotState>,
    instruction: Option<String>,
    step: u64,
    reset_now: bool,
}

impl Session {
    pub fn new(cfg: ClosedLoopConfig) -> Self {
        let (h, a) = match cfg.mode {
            LoopMode::Ensemble { horizon, alpha } => (horizon, alpha),
            _ => (1, COGACT_ENSEMBLE_ALPHA),
        };
        Self {
            ensembler: AdaptiveEnsembler::new(h, a),
            cfg,
            robot: RobotState::default(),
            queue: VecDeque::new(),
            chunk: None,
            pending: Vec::new(),
            instruction: None,
            step: 0,
            reset_now: false,
        }
    }

    pub fn config(&self) -> &ClosedLoopConfig {
        &self.cfg
    }

    fn reset(&mut self) {
        self.robot = RobotState::default();
        self.queue.clear();
        self.ensembler.reset();
        self.chunk = None;
        self.pending.clear();
        self.step = 0;
    }

    /// Starts a step: resets if asked (or the instruction changed), commits chunk mode's
    /// `executed` prefix, and says whether a new plan is needed.
    pub fn begin(&mut self, input: &StepInput) -> Result<Plan> {
        let changed = self
            .instruction
            .as_deref()
            .is_some_and(|i| i != input.instruction);
        self.reset_now = input.reset || changed || self.instruction.is_none();
        if self.reset_now {
            self.reset();
        } else if !self.pending.is_empty() {
            let k = self.pending.len();
            let n = input.executed.unwrap_or(k);
            if n > k {
                return Err(Error::msg(format!(
                    "`executed` = {n}, but the previous chunk held {k} actions"
                )));
            }
            if n > 0 {
                self.robot = self.pending[n - 1];
            }
            self.step += n as u64;
        }
        self.pending.clear();
        self.instruction = Some(input.instruction.clone());
        Ok(match self.cfg.mode {
            LoopMode::Queue { .. } if !self.queue.is_empty() => Plan::Queued,
            _ => Plan::Infer,
        })
    }

    fn process(&self, st: &mut RobotState, a: &[f32], order: ActionOrder) -> Result<Vec<f32>> {
        let mut a = a.to_vec();
        if order == ActionOrder::RotationFirst && a.len() >= 6 {
            // The robot conventions are translation-first.
            let (t, r) = a.split_at_mut(3);
            t.swap_with_slice(&mut r[..3]);
        }
        Ok(robot::process(&self.cfg.robot, st, &a)?.to_vec())
    }

    /// Finishes the step begun by [`Session::begin`]; `fresh` is the new chunk when it asked
    /// for [`Plan::Infer`].
    pub fn finish(&mut self, fresh: Option<PolicyReply>) -> Result<StepReply> {
        let replanned = fresh.is_some();
        if let Some(c) = fresh {
            if c.actions.is_empty() {
                return Err(Error::msg("the policy returned an empty action chunk"));
            }
            if let LoopMode::Queue { execute_first } = self.cfg.mode {
                self.queue = c.actions.iter().take(execute_first).cloned().collect();
            }
            self.chunk = Some(c);
        }
        let chunk = self
            .chunk
            .clone()
            .ok_or_else(|| Error::msg("closed loop: no plan to act from (begin asked for one)"))?;
        let order = chunk.action_order;
        let step = self.step;
        let (actions, robot_actions, queued) = match self.cfg.mode {
            LoopMode::Chunk => {
                let mut st = self.robot;
                let mut rows = Vec::with_capacity(chunk.actions.len());
                for a in &chunk.actions {
                    rows.push(self.process(&mut st, a, order)?);
                    self.pending.push(st);
                }
                (chunk.actions.clone(), rows, 0)
            }
            LoopMode::Queue { .. } => {
                let a = self
                    .queue
                    .pop_front()
                    .ok_or_else(|| Error::msg("closed loop: action queue is empty"))?;
                let mut st = self.robot;
                let r = self.process(&mut st, &a, order)?;
                self.robot = st;
                self.step += 1;
                (vec![a], vec![r], self.queue.len())
            }
            LoopMode::Ensemble { .. } => {
                if !replanned {
                    return Err(Error::msg("ensemble mode needs a new chunk every step"));
                }
                let a = self.ensembler.ensemble_action(&chunk.actions)?;
                let mut st = self.robot;
                let r = self.process(&mut st, &a, order)?;
                self.robot = st;
                self.step += 1;
                (vec![a], vec![r], 0)
            }
        };
        Ok(StepReply {
            mode: self.cfg.mode.name(),
            replanned,
            reset: std::mem::take(&mut self.reset_now),
            step,
            actions,
            robot_actions,
            chunk,
            queued,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::policy::ServerTiming;
    use crate::serve::robot::{Robot, StickyStyle};

    fn reply(actions: Vec<Vec<f32>>) -> PolicyReply {
        PolicyReply {
            raw_actions: actions.clone(),
            actions,
            unnorm_key: None,
            action_order: ActionOrder::TranslationFirst,
            seed: 0,
            robot_id: 0,
            model_calls: 1,
            timing: ServerTiming::default(),
            confidence: None,
        }
    }

    fn chunk(base: f32, k: usize) -> Vec<Vec<f32>> {
        (0..k)
            .map(|i| {
                (0..7)
                    .map(|d| base + i as f32 * 0.1 + d as f32 * 0.01)
                    .collect()
            })
            .collect()
    }

    fn input(reset: bool) -> StepInput {
        StepInput {
            instruction: "go".into(),
            reset,
            executed: None,
        }
    }

    #[test]
    fn ensembler_hand_checked() {
        // alpha 0: plain mean of the overlapping predictions.
        let mut e = AdaptiveEnsembler::new(2, 0.0);
        let a = e
            .ensemble_action(&[vec![1.0, 0.0], vec![3.0, 0.0]])
            .unwrap();
        assert_eq!(a, vec![1.0, 0.0]);
        let a = e
            .ensemble_action(&[vec![0.0, 1.0], vec![9.0, 9.0]])
            .unwrap();
        // step 1: old chunk's action 1 = [3, 0], new chunk's action 0 = [0, 1].
        assert_eq!(a, vec![1.5, 0.5]);
        // alpha 1: weights exp(cos): cos([3,0],[0,1]) = 0, cos(ref, ref) = 1.
        let mut e = AdaptiveEnsembler::new(2, 1.0);
        e.ensemble_action(&[vec![1.0, 0.0], vec![3.0, 0.0]])
            .unwrap();
        let a = e
            .ensemble_action(&[vec![0.0, 1.0], vec![9.0, 9.0]])
            .unwrap();
        let (w0, w1) = (1.0f64, 1.0f64.exp());
        let want = [3.0 * w0 / (w0 + w1), w1 / (w0 + w1)];
        assert!((a[0] as f64 - want[0]).abs() < 1e-6 && (a[1] as f64 - want[1]).abs() < 1e-6);
        // The window slides: a third chunk drops the first.
        let a = e
            .ensemble_action(&[vec![5.0, 5.0], vec![7.0, 7.0]])
            .unwrap();
        // cos([9, 9], [5, 5]) = 1: equal weights.
        assert!(
            (a[0] - 7.0).abs() < 1e-5 && (a[1] - 7.0).abs() < 1e-5,
            "{a:?}"
        );
        assert!(AdaptiveEnsembler::new(3, 0.1)
            .ensemble_action(&chunk(0.0, 2))
            .is_err());
    }

    #[test]
    fn queue_mode_replans_when_empty() {
        let cfg = ClosedLoopConfig {
            mode: LoopMode::Queue { execute_first: 3 },
            robot: RobotConfig::default(),
        };
        cfg.validate(6).unwrap();
        assert!(ClosedLoopConfig {
            mode: LoopMode::Queue { execute_first: 7 },
            ..cfg.clone()
        }
        .validate(6)
        .is_err());
        let mut s = Session::new(cfg);
        let mut seen = Vec::new();
        for i in 0..7 {
            let plan = s.begin(&input(false)).unwrap();
            let fresh = (plan == Plan::Infer).then(|| reply(chunk(i as f32, 6)));
            let r = s.finish(fresh).unwrap();
            seen.push((r.replanned, r.step, r.queued, r.actions[0][0]));
            assert_eq!(r.reset, i == 0);
        }
        let want = [
            (true, 0, 2, 0.0),
            (false, 1, 1, 0.1),
            (false, 2, 0, 0.2),
            (true, 3, 2, 3.0),
            (false, 4, 1, 3.1),
            (false, 5, 0, 3.2),
            (true, 6, 2, 6.0),
        ];
        for (g, w) in seen.iter().zip(want) {
            assert_eq!((g.0, g.1, g.2), (w.0, w.1, w.2));
            assert!((g.3 - w.3).abs() < 1e-6, "{seen:?}");
        }
        // Reset: a new episode re-plans at step 0.
        assert_eq!(s.begin(&input(true)).unwrap(), Plan::Infer);
        let r = s.finish(Some(reply(chunk(9.0, 6)))).unwrap();
        assert!(r.reset && r.replanned && r.step == 0);
        // A new instruction resets too.
        let p = s
            .begin(&StepInput {
                instruction: "other".into(),
                ..input(false)
            })
            .unwrap();
        assert_eq!(p, Plan::Infer);
    }

    #[test]
    fn chunk_mode_commits_executed_prefix() {
        let cfg = ClosedLoopConfig {
            mode: LoopMode::Chunk,
            robot: RobotConfig::new(Robot::GoogleRobot, StickyStyle::Simpler, Some(15), 1.0),
        };
        let mut s = Session::new(cfg);
        let opens = |g: [f32; 6]| -> Vec<Vec<f32>> {
            g.iter().map(|&g| vec![0., 0., 0., 0., 0., 0., g]).collect()
        };
        s.begin(&input(false)).unwrap();
        let r = s
            .finish(Some(reply(opens([1., 1., 1., 0., 0., 0.]))))
            .unwrap();
        let g: Vec<f32> = r.robot_actions.iter().map(|a| a[6]).collect();
        assert_eq!(g, [0., 0., 0., 1., 1., 1.]);
        // The client executed 3 (all open): previous gripper = 1, nothing sticky yet.
        s.begin(&StepInput {
            executed: Some(3),
            ..input(false)
        })
        .unwrap();
        let r = s
            .finish(Some(reply(opens([0., 0., 0., 0., 0., 0.]))))
            .unwrap();
        assert_eq!(r.step, 3);
        let g: Vec<f32> = r.robot_actions.iter().map(|a| a[6]).collect();
        assert_eq!(g, [1.; 6]);
        assert!(s
            .begin(&StepInput {
                executed: Some(7),
                ..input(false)
            })
            .is_err());
    }

    #[test]
    fn ensemble_mode_one_action_per_step() {
        let cfg = ClosedLoopConfig {
            mode: LoopMode::Ensemble {
                horizon: 2,
                alpha: 0.0,
            },
            robot: RobotConfig::default(),
        };
        let mut s = Session::new(cfg);
        s.begin(&input(false)).unwrap();
        let a = s.finish(Some(reply(chunk(0.0, 6)))).unwrap();
        assert_eq!(a.actions.len(), 1);
        assert_eq!(s.begin(&input(false)).unwrap(), Plan::Infer);
        let b = s.finish(Some(reply(chunk(1.0, 6)))).unwrap();
        // mean of chunk0[1] (0.1 + d*0.01) and chunk1[0] (1.0 + d*0.01)
        assert!((b.actions[0][0] - 0.55).abs() < 1e-6, "{:?}", b.actions);
        assert_eq!((b.step, b.replanned), (1, true));
    }
}
