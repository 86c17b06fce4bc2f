"""Closed-loop Meta-World evaluation of a `videovla serve` policy (or of the scripted expert).

Same tasks, camera, resolution, control rate and instructions as examples/metaworld/metaworld_demos.py
(shared through examples/metaworld/metaworld_common.py); placements come from Meta-World's MT1 task list with
seed EVAL_SEED (1000), not the demo seed, so no evaluated episode starts like a training one.
`--placement-seed DEV_SEED` (2000) evaluates on the development placements instead, where settings are chosen.

    videovla serve --checkpoint RUN_DIR/step-N --unnorm-key metaworld_demo --port 8765 &
    venv/metaworld/bin/python examples/metaworld/metaworld_eval.py --port 8765 --episodes 10 --out eval/

    venv/metaworld/bin/python examples/metaworld/metaworld_eval.py --policy expert --out eval-expert/

Loop per episode: render the camera frame, send it with the task instruction (openpi websocket via
the unmodified openpi-client, or `--protocol http` for POST /act), receive the unnormalised K x 7
chunk, execute its first `--execute-first` actions (each mapped back to Meta-World's 4-D action,
gripper effort = 1 - 2 * gripper, and applied for ACTION_REPEAT env steps as in the demos), then
re-plan. An episode succeeds when Meta-World's `info["success"]` is set within `--max-steps`
policy steps. `--policy expert` queries Meta-World's scripted policy every step (closed loop, no
chunking) through the same 7-D round trip: the ceiling; `--policy mean` executes the dataset's mean
action every step (what an action-blind policy that learnt only the average would do), `--policy
random` uniform random actions (baselines). Prints the success table, writes
OUT/results.json and, for the first `--videos-per-task` episodes of each task, the executed rollout
(videos/*.mp4) and its first camera frame (observations/*.png). With `--imagine-checkpoint CKPT`
each of those episodes also gets the future the model imagines from that frame (`videovla imagine`,
imagined/*.mp4) and its imagination-execution motion similarity (`videovla motion-similarity`).
`--report` then writes OUT/report.html (`videovla report`): the success table with Wilson
intervals and, per episode, observation, imagined and executed video side by side.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import pathlib
import shutil
import subprocess
import sys
import time
import urllib.request

import numpy as np
from PIL import Image

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import metaworld_common as C  # noqa: E402


class ServerPolicy:
    """A `videovla serve` client; `chunk(image, instruction, seed)` -> float32 [K, 7]."""

    def __init__(self, args):
        self.args = args
        self.metadata = {}
        if args.protocol == "ws":
            from openpi_client import websocket_client_policy

            self.client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
            self.metadata = self.client.get_server_metadata()
        else:
            self.url = f"http://{args.host}:{args.port}/act"
        self.latencies_ms: list[float] = []
        # The server's agreement confidence per request (present when it runs with --samples N > 1).
        self.confidences: list[float] = []

    def close(self):
        # openpi-client has no close(); closing its connection ends the session with a close frame.
        ws = getattr(getattr(self, "client", None), "_ws", None)
        if ws is not None:
            ws.close()

    def chunk(self, image: np.ndarray, instruction: str, seed: int) -> np.ndarray:
        t0 = time.perf_counter()
        if self.args.protocol == "ws":
            obs = {"observation/image": image, "prompt": instruction, "seed": seed}
            if self.args.unnorm_key:
                obs["unnorm_key"] = self.args.unnorm_key
            reply = self.client.infer(obs)
            actions = np.asarray(reply["actions"], np.float32)
            conf = reply.get("confidence")
        else:
            from PIL import Image

            buf = io.BytesIO()
            Image.fromarray(image).save(buf, format="PNG")
            body = {"image": base64.b64encode(buf.getvalue()).decode(), "instruction": instruction, "seed": seed}
            if self.args.unnorm_key:
                body["unnorm_key"] = self.args.unnorm_key
            req = urllib.request.Request(self.url, data=json.dumps(body).encode(),
                                         headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(req, timeout=600) as r:
                reply = json.loads(r.read())
            actions = np.asarray(reply["actions"], np.float32)
            conf = reply.get("confidence")
        self.latencies_ms.append((time.perf_counter() - t0) * 1e3)
        if isinstance(conf, dict) and conf.get("confidence") is not None:
            self.confidences.append(float(conf["confidence"]))
        if actions.ndim != 2 or actions.shape[1] != C.ACTION_DIM:
            raise RuntimeError(f"server returned actions of shape {actions.shape}, expected [K, {C.ACTION_DIM}]")
        return actions


def run_episode(env, mt1, task, placement, policy, args, ep_seed, mean_action=None):
    """Returns (success, success_step, steps, frames, executed 7-D actions, instruction)."""
    obs = C.reset(env, mt1, placement)
    instr = C.instruction(task, args.instruction_index if args.instruction_index >= 0 else placement)
    frames, executed = [], []
    expert = C.expert(task) if args.policy == "expert" else None
    rng = np.random.default_rng(ep_seed) if args.policy == "random" else None
    queue: list[np.ndarray] = []
    requests = 0
    if policy is not None:
        policy.confidences.clear()
    for t in range(args.max_steps):
        frame = C.render(env)
        frames.append(frame)
        if mean_action is not None:
            a7 = mean_action
        elif rng is not None:
            a7 = np.zeros(C.ACTION_DIM, np.float32)
            a7[:3] = rng.uniform(-1.0, 1.0, 3)
            a7[6] = rng.uniform(0.0, 1.0)
        elif expert is not None:
            a7 = C.mw_to_vla(np.clip(expert.get_action(obs), -1.0, 1.0))
        else:
            if not queue:
                chunk = policy.chunk(frame, instr, ep_seed + requests)
                requests += 1
                queue = list(chunk[: args.execute_first])
            a7 = queue.pop(0)
        executed.append(np.asarray(a7, np.float32))
        obs, _reward, success, trunc, _ = C.step(env, C.vla_to_mw(a7))
        if success:
            frames.append(C.render(env))
            return True, t, t + 1, frames, executed, instr
        if trunc:
            break
    frames.append(C.render(env))
    return False, -1, len(executed), frames, executed, instr


def videovla(args, *cmd) -> str:
    """Runs the videovla binary (`--videovla`), returning its stdout; failures name the command."""
    proc = subprocess.run([args.videovla, *cmd], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"videovla {' '.join(cmd)} failed:\n{proc.stderr.strip()}")
    return proc.stdout


def imagined_psnr(frames_dir: pathlib.Path, executed_frames) -> float | None:
    """PSNR (dB, 8-bit) of the imagined frames 1.. against the executed rollout's frames at the same
    control steps, the rollout resized (area) to the imagined size; frame 0 is the shared start and
    is left out. None when the rollout ended before the second frame."""
    imagined = sorted(frames_dir.glob("*.png"))
    n = min(len(imagined), len(executed_frames))
    if n < 2:
        return None
    se, count = 0.0, 0
    for k in range(1, n):
        a = np.asarray(Image.open(imagined[k]).convert("RGB"), np.float64)
        b = Image.fromarray(executed_frames[k]).resize((a.shape[1], a.shape[0]), Image.BOX)
        se += float(((a - np.asarray(b, np.float64)) ** 2).sum())
        count += a.size
    mse = se / count
    return float("inf") if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def imagine(args, out: pathlib.Path, name: str, obs_png: pathlib.Path, instr: str, executed: pathlib.Path, seed: int,
            executed_frames):
    """The imagined future from an episode's first frame, its motion similarity to the rollout and its
    PSNR against the executed frames."""
    work = out / "imagined" / name
    cmd = ["imagine", "--checkpoint", args.imagine_checkpoint, "--image", str(obs_png), "--instruction", instr,
           "-o", str(work), "--seed", str(seed)]
    if args.unnorm_key:
        cmd += ["--unnorm-key", args.unnorm_key]
    videovla(args, *cmd)
    mp4 = out / "imagined" / f"{name}.mp4"
    shutil.move(str(work / "imagined.mp4"), mp4)
    psnr = imagined_psnr(work / "frames", executed_frames)
    shutil.rmtree(work, ignore_errors=True)
    sim = json.loads(videovla(args, "motion-similarity", "--imagined", str(mp4), "--executed", str(executed),
                              "--json"))
    # null when neither video has moving foreground tracks.
    return mp4, (None if sim.get("similarity") is None else float(sim["similarity"])), psnr


def save_mp4(path: pathlib.Path, frames, fps: float, scale: int):
    import imageio.v2 as imageio

    if scale > 1:
        frames = [np.repeat(np.repeat(f, scale, 0), scale, 1) for f in frames]
    # macro_block_size=1 keeps odd sizes as they are; yuv420p for players/browsers.
    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=1,
                            pixelformat="yuv420p") as w:
        for f in frames:
            w.append_data(f)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", choices=["server", "expert", "mean", "random"], default="server",
                    help="`server`: a running videovla serve; `expert`: Meta-World's scripted policy (ceiling); "
                         "`mean`: the dataset's mean action every step (baseline; needs --norm-stats); "
                         "`random`: uniform random xyz in [-1, 1] and gripper in [0, 1] every step (baseline)")
    ap.add_argument("--norm-stats", default=None,
                    help="norm_stats.json whose `mean` action `--policy mean` executes (key: --unnorm-key or the only one)")
    ap.add_argument("--protocol", choices=["ws", "http"], default="ws", help="openpi websocket or POST /act")
    ap.add_argument("--host", default="127.0.0.1", help="server host")
    ap.add_argument("--port", type=int, default=8000, help="server port")
    ap.add_argument("--unnorm-key", default=None, help="dataset key of the norm stats (default: the server's)")
    ap.add_argument("--tasks", nargs="+", default=C.DEFAULT_TASKS, help="Meta-World v3 tasks")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per task")
    ap.add_argument("--execute-first", type=int, default=3, help="actions executed from each chunk before re-planning")
    ap.add_argument("--max-steps", type=int, default=100,
                    help=f"policy steps per episode (each = {C.ACTION_REPEAT} env steps)")
    ap.add_argument("--instruction-index", type=int, default=0,
                    help="which phrasing of each task's instruction (-1: cycle with the episode)")
    ap.add_argument("--size", type=int, default=C.IMAGE_SIZE, help="camera frame size (as the demos)")
    ap.add_argument("--seed", type=int, default=0, help="base of the per-request sampling seeds")
    ap.add_argument("--drop-shadows", action="store_true",
                    help="draw DROP_SHADOWS (metaworld_common.py), as demos recorded with --drop-shadows show")
    ap.add_argument("--placement-seed", type=int, default=C.EVAL_SEED,
                    help=f"MT1 seed of the placements: {C.EVAL_SEED} (evaluation) or {C.DEV_SEED} (development, "
                         f"where settings are chosen); never the demo seed {C.DEMO_SEED}")
    ap.add_argument("--out", default="metaworld_eval", help="output folder (results.json, videos/)")
    ap.add_argument("--videos-per-task", type=int, default=10, help="episodes per task saved as mp4")
    ap.add_argument("--video-scale", type=int, default=2, help="integer upscaling of the saved videos")
    ap.add_argument("--imagine-checkpoint", default=None,
                    help="checkpoint for `videovla imagine` on each saved episode's first frame (imagined/*.mp4)")
    ap.add_argument("--videovla", default="videovla", help="the videovla binary (imagine, motion-similarity, report)")
    ap.add_argument("--report", action="store_true", help="write OUT/report.html with `videovla report`")
    ap.add_argument("--video-fps", type=float, default=C.CONTROL_HZ / 2,
                    help="frame rate of the saved videos (default: half the 40 Hz control rate, half speed)")
    args = ap.parse_args()
    if args.placement_seed == C.DEMO_SEED:
        ap.error(f"--placement-seed {C.DEMO_SEED} is the demo seed: its placements are the training data's")
    if args.execute_first < 1:
        ap.error("--execute-first must be >= 1")

    C.quiet_policy_warnings()
    out = pathlib.Path(args.out)
    for sub in ("videos", "observations") + (("imagined",) if args.imagine_checkpoint else ()):
        (out / sub).mkdir(parents=True, exist_ok=True)
    policy = ServerPolicy(args) if args.policy == "server" else None
    mean_action = None
    if args.policy == "mean":
        if not args.norm_stats:
            ap.error("--policy mean needs --norm-stats")
        stats = json.loads(pathlib.Path(args.norm_stats).read_text())
        key = args.unnorm_key or (next(iter(stats)) if len(stats) == 1 else None)
        if key not in stats:
            ap.error(f"--unnorm-key must name one of {list(stats)}")
        mean_action = np.asarray(stats[key]["action"]["mean"], np.float32)
    results = {"policy": args.policy, "tasks": {}, "execute_first": args.execute_first,
               "max_steps": args.max_steps, "action_repeat": C.ACTION_REPEAT, **C.render_settings(args.drop_shadows),
               "image_size": args.size, "eval_seed": args.placement_seed,
               "server_metadata": {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                                   for k, v in (policy.metadata if policy else {}).items()}}
    t_all = time.time()
    for task in args.tasks:
        mt1 = C.benchmark(task, args.placement_seed)
        env = C.make_env(task, mt1, size=args.size, drop_shadows=args.drop_shadows)
        eps = []
        t0 = time.time()
        for e in range(args.episodes):
            ok, sstep, steps, frames, acts, instr = run_episode(
                env, mt1, task, e, policy, args, ep_seed=args.seed * 1_000_003 + e * 1000, mean_action=mean_action)
            ep = {"placement": e, "success": ok, "success_step": sstep, "steps": steps, "instruction": instr,
                  "mean_abs_action": np.abs(np.stack(acts)).mean(0).round(4).tolist()}
            if policy is not None and policy.confidences:
                # The first request sees the episode's start; the mean covers the whole rollout.
                ep["confidence_first"] = policy.confidences[0]
                ep["confidence_mean"] = float(np.mean(policy.confidences))
            if e < args.videos_per_task:
                name = f"{task}_ep{e:02d}"
                video = out / "videos" / f"{name}_{'success' if ok else 'fail'}.mp4"
                save_mp4(video, frames, args.video_fps, args.video_scale)
                obs_png = out / "observations" / f"{name}.png"
                Image.fromarray(frames[0]).save(obs_png)
                ep.update(video=str(video.relative_to(out)), observation=str(obs_png.relative_to(out)))
                if args.imagine_checkpoint:
                    mp4, sim, psnr = imagine(args, out, name, obs_png, instr, video, args.seed * 1_000_003 + e * 1000,
                                             frames)
                    ep.update(imagined=str(mp4.relative_to(out)), motion_similarity=sim, imagined_psnr=psnr)
            eps.append(ep)
            print(f"  {task} ep {e}: {'success' if ok else 'fail'} after {steps} steps", flush=True)
        env.close()
        n_ok = sum(x["success"] for x in eps)
        results["tasks"][task] = {"episodes": len(eps), "successes": n_ok, "success_rate": n_ok / len(eps),
                                  "seconds": round(time.time() - t0, 1), "episode_results": eps}
    if policy is not None:
        policy.close()
    if policy is not None and policy.latencies_ms:
        lat = np.asarray(policy.latencies_ms)
        results["requests"] = int(lat.size)
        results["latency_ms"] = {"median": float(np.median(lat)), "p90": float(np.percentile(lat, 90))}
    results["seconds"] = round(time.time() - t_all, 1)
    (out / "results.json").write_text(json.dumps(results, indent=2))

    print(f"\npolicy: {args.policy}" + (f" ({args.protocol}://{args.host}:{args.port})" if policy else "")
          + f", execute first {args.execute_first}, max {args.max_steps} steps x {C.ACTION_REPEAT} env steps")
    print(f"{'task':26s} {'success':>10s} {'rate':>6s} {'mean steps (succ.)':>19s}")
    tot_ok = tot = 0
    for task, r in results["tasks"].items():
        succ_steps = [x["steps"] for x in r["episode_results"] if x["success"]]
        ms = f"{np.mean(succ_steps):.1f}" if succ_steps else "-"
        print(f"{task:26s} {r['successes']:>4d} / {r['episodes']:<3d} {r['success_rate']:>6.0%} {ms:>19s}")
        tot_ok += r["successes"]
        tot += r["episodes"]
    print(f"{'all':26s} {tot_ok:>4d} / {tot:<3d} {tot_ok / max(tot, 1):>6.0%}")
    if "latency_ms" in results:
        print(f"requests: {results['requests']}, latency median {results['latency_ms']['median']:.0f} ms, "
              f"p90 {results['latency_ms']['p90']:.0f} ms")
    print(f"results: {out / 'results.json'}, videos: {out / 'videos'}")
    if args.report:
        print(videovla(args, "report", str(out)).strip())


if __name__ == "__main__":
    main()
