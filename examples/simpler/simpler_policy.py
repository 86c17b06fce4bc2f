#!/usr/bin/env python3
"""A SimplerEnv policy that asks a running `videovla serve` for actions.

    videovla serve --checkpoint CKPT --unnorm-key fractal20220817_data --robot google_robot --port 8000
    python examples/simpler/simpler_policy.py --suite google_vm --port 8000 --episodes 10 --out rollouts/

`VideoVLAInference` has the interface SimplerEnv's evaluator expects (`reset(task_description)`,
`step(image, task_description) -> (raw_action, action)`, `visualize_epoch(...)`), like
`simpler_env/policies/openvla/openvla_model.py` and CogACT's `sim_cogact/cogact_policy.py`:

- `raw_action` = {"world_vector" (3,), "rotation_delta" (3,) roll/pitch/yaw, "open_gripper" (1,)}:
  the unnormalised action;
- `action` = {"world_vector", "rot_axangle", "gripper", "terminate_episode"}: what `env.step` takes,
  post-processed *by the server* (`--robot google_robot|widowx`: euler -> axis-angle, sticky
  relative / binarised gripper, `--action-scale`).

Chunking and ensembling are the server's (`--execute-first N`, `--ensemble`); with a server in the
default chunk mode the client executes the first `exec_horizon` actions of each chunk itself and
reports how many it executed (`executed`) so the server's gripper state follows. Talks openpi's
websocket protocol (openpi-client) or `POST /act` (`transport="http"`). SimplerEnv itself (SAPIEN,
a Vulkan GPU) is only imported by the runner, lazily.

To plug it into SimplerEnv's `main_inference.py`: copy this file to
`simpler_env/policies/videovla/videovla_model.py` and add
`elif args.policy_model == "videovla": model = VideoVLAInference(policy_setup=args.policy_setup, ...)`.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import pathlib
import time
import urllib.request
from typing import Optional, Sequence

import numpy as np

# The paper's SIMPLER suites (VideoVLA Table 1 / appendix Table 5 trial counts); prepackaged
# SimplerEnv env names (`simpler_env.ENVIRONMENTS`). VM = visual matching.
GOOGLE_VM = {
    "pick_coke_can": ["google_robot_pick_horizontal_coke_can", "google_robot_pick_vertical_coke_can",
                      "google_robot_pick_standing_coke_can"],
    "move_near": ["google_robot_move_near"],
    "open_close_drawer": ["google_robot_open_top_drawer", "google_robot_open_middle_drawer",
                          "google_robot_open_bottom_drawer", "google_robot_close_top_drawer",
                          "google_robot_close_middle_drawer", "google_robot_close_bottom_drawer"],
    "open_drawer_place_apple": ["google_robot_place_apple_in_closed_top_drawer"],
}
GOOGLE_VM_TRIALS = {"pick_coke_can": 300, "move_near": 240, "open_close_drawer": 216, "open_drawer_place_apple": 108}
# Variant aggregation: the same four tasks averaged over SimplerEnv's `*_variant_agg.sh` variants
# (backgrounds, lighting, distractors, table textures, cameras); run with those scripts and
# `--policy-model videovla` (not through prepackaged envs).
GOOGLE_VA = {
    "pick_coke_can": ("GraspSingleOpenedCokeCanInScene-v0", "scripts/*pick_coke_can_variant_agg.sh"),
    "move_near": ("MoveNearGoogleInScene-v0", "scripts/*move_near_variant_agg.sh"),
    "open_close_drawer": ("{Open,Close}{Top,Middle,Bottom}DrawerCustomInScene-v0", "scripts/*drawer_variant_agg.sh"),
    "open_drawer_place_apple": ("PlaceIntoClosedTopDrawerCustomInScene-v0", "scripts/*put_in_drawer_variant_agg.sh"),
}
GOOGLE_VA_TRIALS = {"pick_coke_can": 825, "move_near": 600, "open_close_drawer": 378, "open_drawer_place_apple": 189}
WIDOWX_VM = {
    "put_spoon_on_towel": ["widowx_spoon_on_towel"],
    "put_carrot_on_plate": ["widowx_carrot_on_plate"],
    "stack_green_on_yellow": ["widowx_stack_cube"],
    "put_eggplant_in_basket": ["widowx_put_eggplant_in_basket"],
}
WIDOWX_VM_TRIALS = {k: 24 for k in WIDOWX_VM}
SUITES = {"google_vm": (GOOGLE_VM, GOOGLE_VM_TRIALS, "google_robot"),
          "widowx_vm": (WIDOWX_VM, WIDOWX_VM_TRIALS, "widowx_bridge")}
# What the server's `--robot` must be for each SimplerEnv policy_setup.
SETUP_ROBOT = {"google_robot": "google_robot", "widowx_bridge": "widowx"}
# CogACT / OpenVLA defaults per setup.
SETUP_UNNORM_KEY = {"google_robot": "fractal20220817_data", "widowx_bridge": "bridge_orig"}
ACTION_DIM_LABELS = ["x", "y", "z", "roll", "pitch", "yaw", "grasp"]


class VideoVLAInference:
    def __init__(self, host: str = "127.0.0.1", port: int = 8000, policy_setup: str = "google_robot",
                 unnorm_key: Optional[str] = None, exec_horizon: int = 3, transport: str = "ws",
                 seed: Optional[int] = None, timeout: float = 600.0) -> None:
        if policy_setup not in SETUP_ROBOT:
            raise ValueError(f"policy_setup {policy_setup!r}: expected one of {sorted(SETUP_ROBOT)}")
        if transport not in ("ws", "http"):
            raise ValueError(f"transport {transport!r}: expected ws or http")
        self.policy_setup = policy_setup
        self.unnorm_key = unnorm_key or SETUP_UNNORM_KEY[policy_setup]
        self.exec_horizon = exec_horizon
        self.transport = transport
        self.seed = seed
        self.base = f"http://{host}:{port}"
        self.timeout = timeout
        self.session = f"simpler-{id(self):x}-{time.time_ns()}"
        if transport == "ws":
            from openpi_client import websocket_client_policy

            self.client = websocket_client_policy.WebsocketClientPolicy(host, port)
            self.metadata = self.client.get_server_metadata()
            robot = self.metadata.get("closed_loop", {}).get("robot")
            if robot != SETUP_ROBOT[policy_setup]:
                raise ValueError(f"the server post-processes for robot {robot!r}; start it with "
                                 f"--robot {SETUP_ROBOT[policy_setup]} for policy_setup {policy_setup!r}")
        else:
            self.client = None
            self.metadata = {}
        self.task_description = None
        self._reset_pending = True
        self._queue: list = []
        self._executed: Optional[int] = None
        self.replies: list = []

    def reset(self, task_description: str) -> None:
        self.task_description = task_description
        self._reset_pending = True
        self._queue = []
        self._executed = None

    def _query(self, image: np.ndarray) -> dict:
        obs = {"observation/image": np.ascontiguousarray(image, dtype=np.uint8),
               "prompt": self.task_description, "unnorm_key": self.unnorm_key}
        if self._reset_pending:
            obs["reset"] = True
        if self._executed is not None:
            obs["executed"] = self._executed
        if self.seed is not None:
            obs["seed"] = self.seed
        if self.transport == "ws":
            reply = self.client.infer(obs)
        else:
            body = {k: v for k, v in obs.items() if k != "observation/image"}
            body["instruction"] = body.pop("prompt")
            body["session"] = self.session
            body["image"] = {"__numpy__": base64.b64encode(obs["observation/image"].tobytes()).decode(),
                             "dtype": "|u1", "shape": list(obs["observation/image"].shape)}
            req = urllib.request.Request(f"{self.base}/act", data=json.dumps(body).encode(),
                                         headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                reply = json.loads(r.read())
            reply = {k: (np.asarray(v, dtype=np.float32) if k in ("actions", "robot_actions", "raw_actions", "chunk") else v)
                     for k, v in reply.items()}
            if reply.get("robot") != SETUP_ROBOT[self.policy_setup]:
                raise ValueError(f"the server post-processes for robot {reply.get('robot')!r}; start it "
                                 f"with --robot {SETUP_ROBOT[self.policy_setup]}")
        self._reset_pending = False
        self._executed = None
        self.replies.append({k: reply[k] for k in ("mode", "replanned", "reset", "step", "queued") if k in reply})
        return reply

    def step(self, image: np.ndarray, task_description: Optional[str] = None, *args, **kwargs):
        if task_description is not None and task_description != self.task_description:
            self.reset(task_description)
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3, (image.dtype, image.shape)
        if not self._queue:
            reply = self._query(image)
            actions, robot = np.asarray(reply["actions"]), np.asarray(reply["robot_actions"])
            n = min(self.exec_horizon, len(actions)) if reply.get("mode") == "chunk" else 1
            self._queue = [(actions[i], robot[i]) for i in range(n)]
            self._chunk_len = n if reply.get("mode") == "chunk" else None
        a, r = self._queue.pop(0)
        if not self._queue and self._chunk_len is not None:
            self._executed = self._chunk_len
        raw_action = {"world_vector": np.array(a[:3]), "rotation_delta": np.array(a[3:6]),
                      "open_gripper": np.array(a[6:7])}
        action = {"world_vector": np.array(r[:3], dtype=np.float64),
                  "rot_axangle": np.array(r[3:6], dtype=np.float64),
                  "gripper": np.array(r[6:7], dtype=np.float64),
                  "terminate_episode": np.array([0.0])}
        return raw_action, action

    def visualize_epoch(self, predicted_raw_actions: Sequence[dict], images: Sequence[np.ndarray],
                        save_path: str) -> None:
        """Plots the predicted raw actions per dimension under a strip of every third frame (as
        the OpenVLA/CogACT wrappers); matplotlib if installed, else a plain PIL drawing."""
        pred = np.array([np.concatenate([a["world_vector"], a["rotation_delta"], a["open_gripper"]])
                         for a in predicted_raw_actions], dtype=np.float64)
        frames = [np.asarray(im, dtype=np.uint8) for im in images[::3]]
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            return _visualize_pil(pred, frames, save_path)
        fig, axs = plt.subplot_mosaic([["image"] * 7, ACTION_DIM_LABELS])
        fig.set_size_inches([45, 10])
        for d, label in enumerate(ACTION_DIM_LABELS):
            axs[label].plot(pred[:, d], label="predicted action")
            axs[label].set_title(label)
            axs[label].set_xlabel("Time in one episode")
        axs["image"].imshow(_strip(frames))
        axs["image"].set_xlabel("Time in one episode (subsampled)")
        plt.legend()
        plt.savefig(save_path)
        plt.close(fig)


def _strip(frames, height=128):
    from PIL import Image

    out = []
    for f in frames:
        im = Image.fromarray(f)
        out.append(np.asarray(im.resize((max(1, im.width * height // im.height), height))))
    return np.concatenate(out, axis=1) if out else np.zeros((height, height, 3), np.uint8)


def _visualize_pil(pred, frames, save_path, panel=(220, 140)):
    from PIL import Image, ImageDraw

    strip = Image.fromarray(_strip(frames))
    pw, ph = panel
    w = max(strip.width, 7 * pw)
    canvas = Image.new("RGB", (w, strip.height + ph + 20), "white")
    canvas.paste(strip, (0, 0))
    draw = ImageDraw.Draw(canvas)
    top = strip.height + 15
    for d, label in enumerate(ACTION_DIM_LABELS):
        x0 = d * pw
        draw.rectangle([x0 + 5, top, x0 + pw - 5, top + ph - 5], outline="gray")
        draw.text((x0 + 10, top - 13), label, fill="black")
        v = pred[:, d] if len(pred) else np.zeros(1)
        lo, hi = float(v.min()), float(v.max())
        span = hi - lo or 1.0
        pts = [(x0 + 8 + i * (pw - 16) / max(1, len(v) - 1), top + ph - 8 - (float(y) - lo) / span * (ph - 16))
               for i, y in enumerate(v)]
        if len(pts) > 1:
            draw.line(pts, fill="blue", width=2)
    canvas.save(save_path)


def run_suite(args) -> dict:
    """Runs a suite through SimplerEnv's prepackaged visual-matching envs (needs SimplerEnv +
    SAPIEN + a Vulkan GPU)."""
    import simpler_env  # noqa: F401  (lazy: only users with SimplerEnv installed get here)
    from simpler_env.utils.env.observation_utils import get_image_from_maniskill2_obs_dict

    tasks, trials, setup = SUITES[args.suite]
    policy = VideoVLAInference(args.host, args.port, setup, exec_horizon=args.exec_horizon,
                               transport=args.transport)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = {}
    for task, envs in tasks.items():
        wins = total = 0
        for env_name in envs:
            env = simpler_env.make(env_name)
            for ep in range(args.episodes):
                obs, _ = env.reset(seed=ep)
                instruction = env.get_language_instruction()
                policy.reset(instruction)
                image = get_image_from_maniskill2_obs_dict(env, obs)
                images, raws, done, truncated = [image], [], False, False
                while not (done or truncated):
                    raw, act = policy.step(image, instruction)
                    raws.append(raw)
                    obs, _, done, truncated, info = env.step(
                        np.concatenate([act["world_vector"], act["rot_axangle"], act["gripper"]]))
                    instruction = env.get_language_instruction()
                    image = get_image_from_maniskill2_obs_dict(env, obs)
                    images.append(image)
                wins += bool(done)
                total += 1
                if args.visualize:
                    policy.visualize_epoch(raws, images, str(out / f"{env_name}_{ep}.png"))
            env.close()
        table[task] = {"success": wins / max(total, 1), "episodes": total, "paper_trials": trials[task]}
        print(f"{task:28s} {100 * table[task]['success']:5.1f}%  ({wins}/{total})", flush=True)
    (out / f"{args.suite}.json").write_text(json.dumps(table, indent=2) + "\n")
    return table


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", choices=[*SUITES, "google_va"], required=True)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--transport", choices=["ws", "http"], default="ws")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per environment")
    ap.add_argument("--exec-horizon", type=int, default=3, help="chunk-mode server: actions executed per chunk")
    ap.add_argument("--out", default="simpler_rollouts")
    ap.add_argument("--visualize", action="store_true", help="save visualize_epoch plots per episode")
    args = ap.parse_args()
    if args.suite == "google_va":
        lines = [f"  {t}: {env} via SimplerEnv {script} ({GOOGLE_VA_TRIALS[t]} trials in the paper)"
                 for t, (env, script) in GOOGLE_VA.items()]
        raise SystemExit("variant aggregation sweeps are run with SimplerEnv's scripts and "
                         "--policy-model videovla (see this file's docstring):\n" + "\n".join(lines))
    run_suite(args)


if __name__ == "__main__":
    main()
