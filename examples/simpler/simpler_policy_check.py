#!/usr/bin/env python3
"""Checks examples/simpler/simpler_policy.py against a live `videovla serve --robot google_robot` (chunk
mode) on fixed frames, over the openpi websocket and over POST /act (run by tests/serve_openpi.rs):

    videovla serve --checkpoint assets/tiny-videovla --unnorm-key fractal20220817_data --robot google_robot --port 8765 &
    python examples/simpler/simpler_policy_check.py --port 8765

Prints one JSON line; exit status 0 when every check holds.
"""

import argparse
import json
import math
import pathlib
import sys
import tempfile

import numpy as np
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))
import simpler_policy  # noqa: E402


def euler2rotvec(r, p, y):
    """transforms3d euler2axangle (sxyz) as a rotation vector, written out independently."""
    ci, si, cj, sj, ck, sk = (math.cos(r / 2), math.sin(r / 2), math.cos(p / 2), math.sin(p / 2),
                              math.cos(y / 2), math.sin(y / 2))
    w = cj * ci * ck + sj * si * sk
    x = cj * si * ck - sj * ci * sk
    yy = cj * si * sk + sj * ci * ck
    z = cj * ci * sk - sj * si * ck
    n = math.sqrt(x * x + yy * yy + z * z)
    if n < 1e-15:
        return np.zeros(3)
    return np.array([x, yy, z]) / n * 2 * math.acos(max(-1.0, min(1.0, w)))


def frames():
    base = np.asarray(Image.open(ROOT.parents[1] / "assets" / "observation.png").convert("RGB"), dtype=np.uint8)
    out = [base]
    for k in range(1, 7):
        out.append(np.roll(base, 3 * k, axis=1))
    return out


def check(transport, port, failures):
    pol = simpler_policy.VideoVLAInference("127.0.0.1", port, "google_robot", exec_horizon=3,
                                           transport=transport, seed=1)
    imgs = frames()
    pol.reset("pick up the coke can")
    raws, acts = [], []
    for im in imgs:
        raw, act = pol.step(im, "pick up the coke can")
        raws.append(raw)
        acts.append(act)
    for raw, act in zip(raws, acts):
        for k, n in (("world_vector", 3), ("rotation_delta", 3), ("open_gripper", 1)):
            if raw[k].shape != (n,) or not np.isfinite(raw[k]).all():
                failures.append(f"{transport}: raw {k} {raw[k]!r}")
        for k, n in (("world_vector", 3), ("rot_axangle", 3), ("gripper", 1), ("terminate_episode", 1)):
            if np.asarray(act[k]).shape != (n,):
                failures.append(f"{transport}: action {k} shape {np.asarray(act[k]).shape}")
        if not np.allclose(act["world_vector"], raw["world_vector"], atol=1e-6):
            failures.append(f"{transport}: world_vector {act['world_vector']} vs {raw['world_vector']}")
        want = euler2rotvec(*map(float, raw["rotation_delta"]))
        if not np.allclose(act["rot_axangle"], want, atol=1e-5):
            failures.append(f"{transport}: rot_axangle {act['rot_axangle']} vs euler2axangle {want}")
        if act["terminate_episode"][0] != 0.0:
            failures.append(f"{transport}: terminate_episode {act['terminate_episode']}")
    # First step of an episode: relative gripper 0 (no previous action yet).
    if acts[0]["gripper"][0] != 0.0:
        failures.append(f"{transport}: first gripper {acts[0]['gripper']} != 0")
    # Chunk mode, 3 executed per chunk: 7 steps = 3 requests, the first one a reset.
    modes = pol.replies
    if len(modes) != 3 or [m.get("reset") for m in modes] != [True, False, False]:
        failures.append(f"{transport}: replies {modes}")
    if [m.get("step") for m in modes] != [0, 3, 6]:
        failures.append(f"{transport}: server steps {[m.get('step') for m in modes]} (executed not reported?)")
    # Same seed, same first frame, new episode -> the same first action.
    pol.reset("pick up the coke can")
    raw2, _ = pol.step(imgs[0], "pick up the coke can")
    if not np.array_equal(raw2["world_vector"], raws[0]["world_vector"]):
        failures.append(f"{transport}: reset episode gave another first action")
    if pol.replies[-1].get("reset") is not True:
        failures.append(f"{transport}: reset() did not reach the server: {pol.replies[-1]}")
    with tempfile.TemporaryDirectory() as d:
        p = pathlib.Path(d) / "epoch.png"
        pol.visualize_epoch(raws, imgs, str(p))
        if not p.exists() or p.stat().st_size < 1000:
            failures.append(f"{transport}: visualize_epoch wrote nothing usable")
        else:
            Image.open(p).verify()
    return raws[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    args = ap.parse_args()
    failures = []
    ws = check("ws", args.port, failures)
    http = check("http", args.port, failures)
    if not np.allclose(ws["world_vector"], http["world_vector"], atol=1e-6):
        failures.append(f"ws {ws['world_vector']} vs http {http['world_vector']}")
    try:
        simpler_policy.VideoVLAInference("127.0.0.1", args.port, "widowx_bridge")
        failures.append("a widowx policy accepted a google_robot server")
    except ValueError:
        pass
    print(json.dumps({"failures": failures, "first_action": ws["world_vector"].tolist()}))
    raise SystemExit(1 if failures else 0)


if __name__ == "__main__":
    main()
