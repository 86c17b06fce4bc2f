//! Closed-loop post-processing against reference numbers (fixture group `robot`,
//! scripts/fixtures/robot.py): euler -> axis-angle against transforms3d (what the SimplerEnv
//! wrappers call) and scipy, and whole episodes of CogACT's own SimplerEnv policy class
//! (`CogACTInference.step` with its `AdaptiveEnsembler`, sticky / binarised gripper), fed the same
//! recorded chunks as our [`Session`].

mod common;

use common::{fixture, manifest};
use videovla::data::transforms::ActionOrder;
use videovla::serve::closed_loop::{LoopMode, Plan};
use videovla::serve::robot::{euler_to_rotvec, Robot, RobotConfig, StickyStyle};
use videovla::serve::{ClosedLoopConfig, PolicyReply, ServerTiming, Session, StepInput};

fn load(name: &str) -> serde_json::Value {
    let p = fixture("robot").join(name);
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    serde_json::from_value(v.clone()).unwrap()
}

#[test]
fn euler_to_axis_angle_matches_transforms3d_and_scipy() {
    let m = manifest("robot");
    assert!(m["reference"]["transforms3d"].is_string());
    let cases = load("euler.json");
    let mut n_scipy = 0;
    for c in cases.as_array().unwrap() {
        let rpy = floats(&c["rpy"]);
        let got = euler_to_rotvec(rpy[0], rpy[1], rpy[2]);
        let want = floats(&c["transforms3d"]);
        for k in 0..3 {
            assert!(
                (got[k] - want[k]).abs() < 1e-12,
                "{rpy:?}: {got:?} vs transforms3d {want:?}"
            );
        }
        // transforms3d does not canonicalise the angle to [0, π]; scipy does. They agree below π.
        let norm = got.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm < std::f64::consts::PI - 1e-6 {
            let s = floats(&c["scipy"]);
            for k in 0..3 {
                assert!(
                    (got[k] - s[k]).abs() < 1e-8,
                    "{rpy:?}: {got:?} vs scipy {s:?}"
                );
            }
            n_scipy += 1;
        }
    }
    assert!(n_scipy >= 30, "only {n_scipy} cases compared with scipy");
}

fn reply(chunk: Vec<Vec<f32>>) -> PolicyReply {
    PolicyReply {
        raw_actions: chunk.clone(),
        actions: chunk,
        unnorm_key: None,
        action_order: ActionOrder::TranslationFirst,
        seed: 0,
        robot_id: 0,
        model_calls: 1,
        timing: ServerTiming::default(),
        confidence: None,
    }
}

#[test]
fn episodes_match_cogact_simpler_policy() {
    let runs = load("cogact.json");
    let mut worst = (0f64, 0f64);
    for run in runs.as_array().unwrap() {
        let setup = run["policy_setup"].as_str().unwrap();
        let robot = match setup {
            "google_robot" => Robot::GoogleRobot,
            _ => Robot::WidowX,
        };
        let mode = if run["ensemble"].as_bool().unwrap() {
            LoopMode::Ensemble {
                horizon: run["horizon"].as_u64().unwrap() as usize,
                alpha: run["alpha"].as_f64().unwrap(),
            }
        } else {
            // CogACT without ensembling re-plans every step and executes action 0.
            LoopMode::Queue { execute_first: 1 }
        };
        let repeat = run["sticky_repeat"].as_u64().unwrap() as usize;
        let cfg = ClosedLoopConfig {
            mode,
            robot: RobotConfig::new(robot, StickyStyle::CogAct, Some(repeat), 1.0),
        };
        let mut s = Session::new(cfg);
        for (i, st) in run["steps"].as_array().unwrap().iter().enumerate() {
            let chunk: Vec<Vec<f32>> = serde_json::from_value(st["chunk"].clone()).unwrap();
            let input = StepInput {
                instruction: st["instruction"].as_str().unwrap().into(),
                reset: false,
                executed: None,
            };
            assert_eq!(s.begin(&input).unwrap(), Plan::Infer);
            let r = s.finish(Some(reply(chunk))).unwrap();
            let raw = floats(&st["raw_action"]);
            let act = floats(&st["action"]);
            for k in 0..7 {
                let d_raw = (r.actions[0][k] as f64 - raw[k]).abs();
                let d_act = (r.robot_actions[0][k] as f64 - act[k]).abs();
                worst = (worst.0.max(d_raw), worst.1.max(d_act));
                assert!(
                    d_raw < 1e-6 && d_act < 1e-5,
                    "{setup} ensemble={} step {i} dim {k}: raw {:?} vs {raw:?}, action {:?} vs {act:?}",
                    run["ensemble"],
                    r.actions[0],
                    r.robot_actions[0]
                );
            }
            assert_eq!(st["terminate_episode"].as_f64(), Some(0.0));
        }
    }
    eprintln!(
        "max |diff| vs CogACT: raw {:.2e}, processed {:.2e}",
        worst.0, worst.1
    );
}
