"""Shared Meta-World setup for examples/metaworld/metaworld_demos.py (recording) and examples/metaworld/metaworld_eval.py
(closed-loop evaluation): the tasks and their scripted experts, the instruction templates, the
camera and resolution, the offscreen renderer settings, and the 4-D <-> 7-D action mapping.

Runs in the Meta-World venv (examples/metaworld/requirements.txt); imports neither TensorFlow nor
anything of the Rust project.

Action convention (videovla / OpenVLA 7-D, translation first):
    [dx, dy, dz, droll, dpitch, dyaw, gripper]
    dx, dy, dz   = Meta-World's xyz action clipped to its action space [-1, 1] (the env multiplies it
                   by `action_scale` = 1/100, so 1.0 = a 1 cm mocap displacement per step), unscaled
    droll..dyaw  = 0 (Meta-World's Sawyer keeps a fixed gripper orientation)
    gripper      = (1 - grab_effort) / 2, grab_effort in [-1, 1] being Meta-World's 4th action
                   (+1 closes the fingers, -1 opens them): 1 = open, 0 = closed, as in the OXE
                   convention; in-between efforts stay in-between (push's 0.6 -> 0.2)
The mapping is linear and exactly inverted by `vla_to_mw` (grab_effort = 1 - 2 * gripper).
"""

from __future__ import annotations

import os

# MuJoCo picks its GL backend at import time: EGL (Mesa, no display needed) unless the caller set
# one (MUJOCO_GL=osmesa works too, ~2x slower). Must happen before `import mujoco`.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import warnings  # noqa: E402

import numpy as np  # noqa: E402

# Task name -> (scripted expert class in metaworld.policies, instruction phrasings).
# The first phrasing is the canonical one (used by the evaluation unless --instruction-index says
# otherwise); demos cycle through all of them.
TASKS: dict[str, tuple[str, list[str]]] = {
    "reach-v3": (
        "SawyerReachV3Policy",
        ["reach the goal", "move the gripper to the target", "reach the target position"],
    ),
    "push-v3": (
        "SawyerPushV3Policy",
        ["push the puck to the goal", "push the red puck to the target", "slide the puck to the green dot"],
    ),
    "drawer-open-v3": (
        "SawyerDrawerOpenV3Policy",
        ["open the drawer", "pull the drawer open", "pull out the green drawer"],
    ),
    "button-press-topdown-v3": (
        "SawyerButtonPressTopdownV3Policy",
        ["press the button", "push the button down", "press the red button from the top"],
    ),
}
DEFAULT_TASKS = list(TASKS)

# Fixed camera: `corner3` of Meta-World's xyz_base.xml, moved by CAMERA_SHIFT (world metres) and
# narrowed from 45 to CAMERA_FOVY degrees so that it frames the tasks' workspace (every MT1 object
# and goal range of the four tasks) rather than the whole table: at 64 px a 10 cm object shift at
# the workspace centre is 6.9 px sideways instead of the stock view's 3.7 (under one latent cell).
# 96x96 frames (~2.7 KB per JPEG frame at quality 80, so ~200 episodes fit in 25 MB).
# Meta-World's corner cameras are rolled by 180 degrees (the scene comes out
# upside down through gymnasium's renderer, which already undoes OpenGL's bottom-up rows), so
# frames are rotated by 180 degrees (`[::-1, ::-1]`), which keeps them a physical camera view
# (a vertical flip alone would mirror the scene).
CAMERA = "corner3"
CAMERA_SHIFT = (-0.3, 0.15, 0.0)
CAMERA_FOVY = 30.0
IMAGE_SIZE = 96
ROTATE_180 = True

# What the camera must show to make a task solvable from pixels, rendered larger or brighter (visual
# only: sites and colours take no part in MuJoCo's contacts or in the tasks' rewards). Reach and
# push draw their goal as a 2 cm sphere, under 3 px at 64x64, which an 8x downsampling VAE drops:
# it is drawn at the task's success radius instead (`reach_dist <= 0.05` in SawyerReachV3Env,
# `TARGET_RADIUS = 0.05` in SawyerPushV3Env), so the marker is the region the hand or puck must
# enter. Push's puck is textured dark red on the brown table; untextured it renders in a flat colour.
# The Sawyer arm is red, so reach's red goal and push's red puck vanish under it exactly when the
# policy must judge how far off they are: both are recoloured away from the arm's hue.
GOAL_MARKER_RADIUS = {"reach-v3": 0.05, "push-v3": 0.05}
GOAL_MARKER_RGBA = {"reach-v3": (0.1, 0.9, 0.1, 1.0)}
UNTEXTURED_GEOMS = {"push-v3": ["objGeom"]}
GEOM_RGBA = {"push-v3": {"objGeom": (1.0, 0.85, 0.0, 1.0)}}

# Meta-World's MT1 task lists (object/goal placements) are drawn from a seed: demos use seed
# DEMO_SEED, the closed-loop evaluation EVAL_SEED, so evaluation placements are not the training
# ones. Settings of the policy (sampler steps, chunk execution) are chosen on DEV_SEED's placements,
# never on EVAL_SEED's. Each MT1 benchmark holds MT1_TASKS placements.
# Drop shadows (opt-in, `--drop-shadows` of the recorder and the evaluation; both must agree): flat
# discs drawn on the table straight below the hand, reach's goal and push's puck, as a light from
# above would cast them. From one camera a goal off in depth looks the same as a near one; its
# shadow on the table says where it is, and the hand's shadow says where the hand is. Push's disc
# also shows the 2 cm puck, which the arm hides from above. Scene markers only: nothing in the
# physics or the rewards changes. Per task: (what, disc radius in m, RGBA); `hand` is the gripper's
# centre, `goal` the task's target, anything else a body name.
DROP_SHADOWS = {
    "reach-v3": [("hand", 0.025, (0.12, 0.08, 0.05, 1.0)), ("goal", 0.05, (0.0, 0.4, 0.0, 1.0))],
    "push-v3": [("hand", 0.025, (0.12, 0.08, 0.05, 1.0)), ("obj", 0.035, (1.0, 0.85, 0.0, 1.0))],
}
TABLE_TOP_Z = 0.0

DEMO_SEED = 0
EVAL_SEED = 1000
DEV_SEED = 2000
MT1_TASKS = 50

# Env step = frame_skip 5 x timestep 2.5 ms = 12.5 ms -> 80 Hz simulation control (checked at run
# time). One videovla step applies its action for ACTION_REPEAT env steps (frame skip), so the
# dataset and the policy run at CONTROL_HZ = 40 Hz: half the frames to store (the data budget) and
# twice the motion per frame; Meta-World's experts succeed as well at 40 Hz (see the README).
ENV_HZ = 80.0
ACTION_REPEAT = 2
CONTROL_HZ = ENV_HZ / ACTION_REPEAT
ACTION_DIM = 7
MW_ACTION_DIM = 4


def mw_to_vla(a4) -> np.ndarray:
    """Meta-World 4-D action -> videovla 7-D action (see the module docstring)."""
    a4 = np.clip(np.asarray(a4, np.float64), -1.0, 1.0)
    out = np.zeros(ACTION_DIM, np.float32)
    out[:3] = a4[:3]
    out[6] = (1.0 - a4[3]) / 2.0
    return out


def vla_to_mw(a7) -> np.ndarray:
    """videovla 7-D action -> Meta-World 4-D action; rotation dims are ignored (the Sawyer's
    orientation is fixed), values are clipped to Meta-World's action space."""
    a7 = np.asarray(a7, np.float64).reshape(-1)
    if a7.shape[0] != ACTION_DIM:
        raise ValueError(f"expected a {ACTION_DIM}-D action, got shape {a7.shape}")
    out = np.empty(MW_ACTION_DIM, np.float32)
    out[:3] = a7[:3]
    out[3] = 1.0 - 2.0 * a7[6]
    return np.clip(out, -1.0, 1.0)


def instruction(task: str, index: int) -> str:
    phrasings = TASKS[task][1]
    return phrasings[index % len(phrasings)]


def expert(task: str):
    """Meta-World's own scripted policy for `task`."""
    import metaworld.policies as P

    return getattr(P, TASKS[task][0])()


def benchmark(task: str, seed: int):
    """Meta-World's MT1 benchmark for `task`: its env class and MT1_TASKS seeded placements."""
    import metaworld

    if task not in TASKS:
        raise SystemExit(f"unknown task `{task}`; known: {', '.join(TASKS)}")
    return metaworld.MT1(task, seed=seed)


def make_env(task: str, mt1, size: int = IMAGE_SIZE, camera: str = CAMERA, drop_shadows: bool = False):
    """The task's env rendering `size`x`size` RGB from `camera`, shadows and reflections off
    (cheap and deterministic on a software renderer), with the task's goal marker and puck drawn
    as GOAL_MARKER_RADIUS, GOAL_MARKER_RGBA, UNTEXTURED_GEOMS and GEOM_RGBA say, and with
    `drop_shadows` the discs of DROP_SHADOWS drawn by `render`."""
    env = mt1.train_classes[task](render_mode="rgb_array", camera_name=camera, width=size, height=size)
    env.videovla_drop_shadows = DROP_SHADOWS.get(task, []) if drop_shadows else []
    m = env.model
    # No reflections, no shadow maps, no multisampling: set before the first render, which creates
    # the GL context from these values.
    m.mat_reflectance[:] = 0.0
    m.light_castshadow[:] = 0
    m.vis.quality.shadowsize = 0
    m.vis.quality.offsamples = 0
    import mujoco

    def ident(kind, name):
        return mujoco.mj_name2id(m, kind, name)

    if camera == CAMERA:
        cam = ident(mujoco.mjtObj.mjOBJ_CAMERA, camera)
        m.cam_pos[cam] += np.asarray(CAMERA_SHIFT)
        m.cam_fovy[cam] = CAMERA_FOVY
    if task in GOAL_MARKER_RADIUS:
        m.site_size[ident(mujoco.mjtObj.mjOBJ_SITE, "goal"), 0] = GOAL_MARKER_RADIUS[task]
    if task in GOAL_MARKER_RGBA:
        m.site_rgba[ident(mujoco.mjtObj.mjOBJ_SITE, "goal")] = GOAL_MARKER_RGBA[task]
    for name in UNTEXTURED_GEOMS.get(task, []):
        m.geom_matid[ident(mujoco.mjtObj.mjOBJ_GEOM, name)] = -1
    for name, rgba in GEOM_RGBA.get(task, {}).items():
        m.geom_rgba[ident(mujoco.mjtObj.mjOBJ_GEOM, name)] = rgba
    if abs(1.0 / env.dt - ENV_HZ) > 1e-6:
        warnings.warn(f"{task}: env control rate is {1.0 / env.dt} Hz, not {ENV_HZ}")
    return env


def render_settings(drop_shadows: bool = False) -> dict:
    """What `make_env` changes in the rendering, as recorded beside demos and evaluation results."""
    return {"camera": CAMERA, "camera_shift": list(CAMERA_SHIFT), "camera_fovy": CAMERA_FOVY,
            "goal_marker_radius": GOAL_MARKER_RADIUS, "goal_marker_rgba": GOAL_MARKER_RGBA,
            "untextured_geoms": UNTEXTURED_GEOMS, "geom_rgba": GEOM_RGBA,
            "drop_shadows": DROP_SHADOWS if drop_shadows else {}}


def reset(env, mt1, placement: int):
    """Resets `env` to MT1 placement `placement` (object/goal positions); returns the state obs."""
    env.set_task(mt1.train_tasks[placement % len(mt1.train_tasks)])
    obs, _ = env.reset()
    return obs


def step(env, a4, repeat: int = ACTION_REPEAT):
    """Applies the 4-D action `a4` for `repeat` env steps. Returns (obs, reward of the last env step,
    success seen at any of them, truncated, env steps taken)."""
    success, n = False, 0
    obs, reward, trunc = None, 0.0, False
    for _ in range(repeat):
        obs, reward, _term, trunc, info = env.step(np.asarray(a4, np.float32))
        n += 1
        success = success or bool(info["success"])
        if trunc:
            break
    return obs, float(reward), success, trunc, n


def shadow_position(env, what: str) -> np.ndarray:
    """World position of a DROP_SHADOWS entry: the gripper's centre, the task's goal, or a body."""
    if what == "hand":
        return np.asarray(env.tcp_center)
    if what == "goal":
        return np.asarray(env._target_pos)
    return np.asarray(env.data.body(what).xpos)


def shadow_discs(env) -> list[dict]:
    """The drop-shadow discs of `env`'s current state (`make_env(drop_shadows=True)`): a 1 mm flat
    cylinder on the table straight below each DROP_SHADOWS entry, as (size, pos, rgba)."""
    discs = []
    for what, radius, rgba in getattr(env, "videovla_drop_shadows", []):
        p = shadow_position(env, what)
        discs.append({"size": np.array([radius, radius, 0.0005]),
                      "pos": np.array([p[0], p[1], TABLE_TOP_Z + 0.0008]), "rgba": np.asarray(rgba, float)})
    return discs


def render(env) -> np.ndarray:
    """The current camera frame, uint8 [H, W, 3], upright."""
    discs = shadow_discs(env)
    if discs:
        import mujoco

        # gymnasium's offscreen viewer draws the markers added since its last frame, then forgets them.
        viewer = env.mujoco_renderer._get_viewer("rgb_array")
        for d in discs:
            viewer.add_marker(type=mujoco.mjtGeom.mjGEOM_CYLINDER, **d)
    img = env.render()
    if ROTATE_180:
        img = img[::-1, ::-1]
    return np.ascontiguousarray(img)


def proprio(obs) -> np.ndarray:
    """Proprioceptive state stored with each step: hand xyz and gripper opening (obs[0:4])."""
    return np.asarray(obs[:4], np.float32)


def quiet_policy_warnings():
    # Meta-World's policies warn on every `move(p=...)` with gains that saturate the [-1, 1] clip.
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
