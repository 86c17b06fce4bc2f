"""Scripted-expert Meta-World demonstrations as an RLDS dataset (TFDS-written TFRecord shards).

Two stages, one per venv (Meta-World's numpy pin and TensorFlow's differ):

  record  (Meta-World venv, examples/metaworld/requirements.txt): runs Meta-World's own scripted
          policy on seeded MT1 placements of each task, renders the fixed camera offscreen
          (MuJoCo EGL/OSMesa on CPU, shadows and reflections off), stores JPEG frames + a
          per-episode .npz under --raw, and prints the expert's success rate per task.
  write   (data venv, scripts/fixtures/requirements-data.txt): a TFDS GeneratorBasedBuilder
          `metaworld_demo` 1.0.0 turns --raw into `--out/metaworld_demo/1.0.0/` (dataset_info.json,
          features.json, `metaworld_demo-{train,val}.tfrecord-*`), the JPEG bytes kept verbatim.
  all     record, then write with --data-python.

    venv/metaworld/bin/python examples/metaworld/metaworld_demos.py all --raw /tmp/mw-raw \
        --out assets/demo-data --data-python venv/data/bin/python

Only successful expert episodes enter the dataset (failures are counted in the success rate and
dropped). Per task, the first --train-episodes successes go to split `train` and the next
--val-episodes to split `val` (held out). Action convention: see examples/metaworld/metaworld_common.py.

With --action-noise, the first --noise-episodes `train` episodes of each task execute the expert's
action plus Gaussian noise on xyz (held for --noise-hold steps) while storing the expert's clean
action as the label (DART, Laskey et al. 2017): the data then shows how the expert recovers from
the small drifts a learned policy makes. `val` episodes are always clean. With --drop-shadows the
frames show metaworld_common.DROP_SHADOWS (the evaluation must then pass it too).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

DATASET_NAME = "metaworld_demo"
DATASET_VERSION = "1.0.0"
SPLITS = ("train", "val")


# ----------------------------------------------------------------------------------------- record
class ExecutionNoise:
    """The executed action of a noise-injected demo: the expert's xyz plus a Gaussian offset of std
    `sigma` (Meta-World units), redrawn every `hold` steps and clipped to the action space; the
    gripper is left alone. The draws come from one stream per (task, placement), so an episode's
    noise does not depend on what was recorded before it."""

    def __init__(self, sigma: float, hold: int, task_index: int, placement: int, seed: int):
        if sigma < 0 or hold < 1:
            raise ValueError(f"noise std must be >= 0 and hold >= 1, got {sigma} and {hold}")
        self.sigma, self.hold = float(sigma), int(hold)
        self.rng = np.random.default_rng([seed, task_index, placement])
        self.offset = np.zeros(3)

    def __call__(self, t: int, a4: np.ndarray) -> np.ndarray:
        out = np.array(a4, np.float32, copy=True)
        if self.sigma == 0.0:
            return out
        if t % self.hold == 0:
            self.offset = self.rng.normal(0.0, self.sigma, 3)
        out[:3] = np.clip(out[:3] + self.offset, -1.0, 1.0)
        return out


def record_episode(env, mt1, task, placement, policy, args, ep_dir: pathlib.Path, instr: str,
                   noise: float = 0.0):
    """One expert rollout from MT1 placement `placement`. Step t stores the frame and state seen
    before action t; the action is applied for ACTION_REPEAT env steps. Stops `post_success` steps
    after the first success, or at `max_steps`. With `noise` > 0 the executed action is perturbed
    by `ExecutionNoise`; the stored label stays the expert's."""
    import metaworld_common as C
    from PIL import Image

    obs = C.reset(env, mt1, placement)
    ep_dir.mkdir(parents=True, exist_ok=True)
    actions, actions_mw, states, rewards, successes = [], [], [], [], []
    success_step = -1
    t = 0
    perturb = ExecutionNoise(noise, args.noise_hold, list(C.TASKS).index(task), placement, C.DEMO_SEED)
    while t < args.max_steps:
        frame = C.render(env)
        Image.fromarray(frame).save(ep_dir / f"frame_{t:04d}.jpg", format="JPEG", quality=args.jpeg_quality)
        a4 = np.clip(policy.get_action(obs), -1.0, 1.0).astype(np.float32)
        a7 = C.mw_to_vla(a4)
        states.append(C.proprio(obs))
        # Execute the stored action (through the 7-D round trip, exact), plus the noise if any, for
        # ACTION_REPEAT env steps.
        obs, reward, success, trunc, _ = C.step(env, perturb(t, C.vla_to_mw(a7)))
        actions.append(a7)
        # The expert's action, the label's source (the executed one differs by the noise, if any).
        actions_mw.append(a4)
        rewards.append(reward)
        successes.append(success)
        t += 1
        if success and success_step < 0:
            success_step = t - 1
        if success_step >= 0 and t - 1 - success_step >= args.post_success:
            break
        if trunc:
            break
    np.savez(
        ep_dir / "episode.npz",
        action=np.stack(actions),
        action_metaworld=np.stack(actions_mw),
        state=np.stack(states),
        reward=np.asarray(rewards, np.float32),
        step_success=np.asarray(successes, bool),
    )
    meta = {"task": task, "placement": int(placement), "instruction": instr, "success": success_step >= 0,
            "success_step": int(success_step), "num_steps": t, "action_noise": noise}
    (ep_dir / "episode.json").write_text(json.dumps(meta))
    return meta


def cmd_record(args):
    import metaworld_common as C

    C.quiet_policy_warnings()
    raw = pathlib.Path(args.raw)
    if raw.exists():
        shutil.rmtree(raw)
    raw.mkdir(parents=True)
    summary = {"tasks": {}, **C.render_settings(args.drop_shadows), "image_size": args.size, "control_hz": C.CONTROL_HZ,
               "action_repeat": C.ACTION_REPEAT, "seed": C.DEMO_SEED, "jpeg_quality": args.jpeg_quality, "post_success": args.post_success,
               "max_steps": args.max_steps, "action_noise": args.action_noise, "noise_hold": args.noise_hold,
               "noise_episodes": args.noise_episodes}
    want = args.train_episodes + args.val_episodes
    for task in args.tasks:
        mt1 = C.benchmark(task, C.DEMO_SEED)
        env = C.make_env(task, mt1, size=args.size, drop_shadows=args.drop_shadows)
        policy = C.expert(task)
        kept = {s: [] for s in SPLITS}
        attempts, successes, noisy_failures, t0 = 0, 0, 0, time.time()
        placement = 0
        while len(kept["train"]) + len(kept["val"]) < want:
            if placement >= C.MT1_TASKS:
                raise SystemExit(f"{task}: only {successes} successes in {C.MT1_TASKS} placements, need {want}")
            split = "train" if len(kept["train"]) < args.train_episodes else "val"
            idx = len(kept[split])
            ep_dir = raw / split / task / f"ep_{idx:03d}"
            instr = C.instruction(task, idx)
            noisy = split == "train" and idx < args.noise_episodes
            meta = record_episode(env, mt1, task, placement, policy, args, ep_dir, instr,
                                  args.action_noise if noisy else 0.0)
            if noisy and not meta["success"]:
                # The noise, not the expert, failed: the placement is recorded clean instead, so the
                # splits keep the placements of a clean recording.
                noisy_failures += 1
                shutil.rmtree(ep_dir)
                meta = record_episode(env, mt1, task, placement, policy, args, ep_dir, instr)
            attempts += 1
            if meta["success"]:
                successes += 1
                kept[split].append(meta)
            else:
                shutil.rmtree(ep_dir)
            placement += 1
        env.close()
        steps = [m["num_steps"] for s in SPLITS for m in kept[s]]
        noisy = [m for m in kept["train"] if m["action_noise"] > 0]
        summary["tasks"][task] = {
            "attempts": attempts, "successes": successes, "success_rate": successes / attempts,
            "train": len(kept["train"]), "val": len(kept["val"]),
            "val_placements": [m["placement"] for m in kept["val"]],
            "mean_steps": float(np.mean(steps)), "mean_success_step": float(np.mean(
                [m["success_step"] for s in SPLITS for m in kept[s]])),
            "noisy_train": len(noisy), "noisy_failures": noisy_failures,
            "instructions": C.TASKS[task][1], "seconds": round(time.time() - t0, 1),
        }
        print(f"{task:26s} expert success {successes}/{attempts} = {successes / attempts:.0%}  "
              f"kept train {len(kept['train'])} ({len(noisy)} noisy, {noisy_failures} noisy failed) "
              f"val {len(kept['val'])}  mean length {np.mean(steps):.1f} steps  "
              f"({time.time() - t0:.0f} s)", flush=True)
    (raw / "summary.json").write_text(json.dumps(summary, indent=2))


# ------------------------------------------------------------------------------------------ write
def _builder(tfds, raw: pathlib.Path, summary: dict):
    f = tfds.features
    size = summary["image_size"]

    def episodes(split):
        d = raw / split
        eid = 0
        for task in sorted(p.name for p in d.iterdir()) if d.is_dir() else []:
            for ep in sorted((d / task).iterdir()):
                yield task, ep, eid
                eid += 1

    class MetaworldDemo(tfds.core.GeneratorBasedBuilder, skip_registration=True):
        name = DATASET_NAME
        VERSION = tfds.core.Version(DATASET_VERSION)
        RELEASE_NOTES = {DATASET_VERSION: "Scripted-expert Meta-World v3 demos (examples/metaworld/metaworld_demos.py)."}

        def _info(self):
            steps = f.Dataset({
                "observation": f.FeaturesDict({
                    "image": f.Image(shape=(size, size, 3), dtype=np.uint8, encoding_format="jpeg",
                                     doc=f"camera {summary['camera']}, rotated 180 deg to be upright"),
                    "state": f.Tensor(shape=(4,), dtype=np.float32, doc="hand xyz (m), gripper opening"),
                }),
                "action": f.Tensor(shape=(7,), dtype=np.float32,
                                   doc="[dx,dy,dz (Meta-World units: 1 = 1 cm per env step, applied for "
                                       f"{summary['action_repeat']} env steps), 0,0,0, gripper 1=open 0=closed]"),
                "action_metaworld": f.Tensor(shape=(4,), dtype=np.float32,
                                             doc="the expert's 4-D action (executed unless recorded with noise)"),
                "language_instruction": f.Text(),
                "reward": f.Scalar(dtype=np.float32, doc="Meta-World v2 reward of the last env step"),
                "discount": f.Scalar(dtype=np.float32),
                "is_first": f.Scalar(dtype=np.bool_),
                "is_last": f.Scalar(dtype=np.bool_),
                "is_terminal": f.Scalar(dtype=np.bool_),
                "is_success": f.Scalar(dtype=np.bool_),
            })
            meta = f.FeaturesDict({
                "task": f.Text(),
                "episode_id": f.Scalar(dtype=np.int32),
                "placement": f.Scalar(dtype=np.int32),
                "success_step": f.Scalar(dtype=np.int32),
            })
            return tfds.core.DatasetInfo(
                builder=self,
                description=("Meta-World v3 scripted-expert demonstrations for videovla: "
                             + ", ".join(summary["tasks"]) + f"; {size}x{size} JPEG frames at "
                             f"{summary['control_hz']:g} Hz; 7-D actions [xyz, rpy=0, gripper 1=open]."),
                features=f.FeaturesDict({"steps": steps, "episode_metadata": meta}),
                homepage="https://github.com/Farama-Foundation/Metaworld",
                # Episodes stay in generation order (task, then episode): TFDS's shuffle is not
                # reproducible across runs, and readers shuffle anyway.
                disable_shuffling=True,
            )

        def _split_generators(self, dl_manager):
            return {s: self._generate_examples(s) for s in SPLITS}

        def _generate_examples(self, split):
            for task, ep, eid in episodes(split):
                d = np.load(ep / "episode.npz")
                meta = json.loads((ep / "episode.json").read_text())
                T = d["action"].shape[0]
                steps = []
                for t in range(T):
                    steps.append({
                        "observation": {"image": str(ep / f"frame_{t:04d}.jpg"), "state": d["state"][t]},
                        "action": d["action"][t],
                        "action_metaworld": d["action_metaworld"][t],
                        "language_instruction": meta["instruction"],
                        "reward": np.float32(d["reward"][t]),
                        "discount": np.float32(1.0),
                        "is_first": t == 0,
                        "is_last": t == T - 1,
                        "is_terminal": t == T - 1 and meta["success"],
                        "is_success": bool(d["step_success"][t]),
                    })
                yield f"{split}/{task}/{ep.name}", {
                    "steps": steps,
                    "episode_metadata": {"task": task, "episode_id": np.int32(eid),
                                         "placement": np.int32(meta["placement"]),
                                         "success_step": np.int32(meta["success_step"])},
                }

    return MetaworldDemo


def cmd_write(args):
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    import tensorflow_datasets as tfds

    raw = pathlib.Path(args.raw)
    summary = json.loads((raw / "summary.json").read_text())
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cls = _builder(tfds, raw, summary)
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        b = cls(data_dir=tmp)
        # One shard per split: the dataset is a few MB.
        b.download_and_prepare(download_config=tfds.download.DownloadConfig(max_shard_size=64 << 20))
        src = pathlib.Path(b.data_dir)
        # Read back through TFDS as a check (episode counts per split).
        rb = tfds.builder_from_directory(str(src))
        counts = {s: sum(1 for _ in rb.as_dataset(split=s)) for s in SPLITS}
        (src / "metaworld_summary.json").write_text(json.dumps(summary, indent=2))
        dst = out / DATASET_NAME / DATASET_VERSION
        # Atomic replace: the new version dir is complete before it takes the name.
        dst.parent.mkdir(parents=True, exist_ok=True)
        staged = dst.parent / (DATASET_VERSION + ".new")
        if staged.exists():
            shutil.rmtree(staged)
        shutil.copytree(src, staged)
        for p in staged.iterdir():
            fd = os.open(p, os.O_RDONLY)
            os.fsync(fd)
            os.close(fd)
        if dst.exists():
            shutil.rmtree(dst)
        os.rename(staged, dst)
    total = sum(p.stat().st_size for p in dst.iterdir())
    print(f"wrote {dst}: {counts} episodes, {total / 1e6:.2f} MB")


def parse():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    def rec_opts(p):
        p.add_argument("--raw", required=True, help="folder for the recorded frames/episodes (replaced)")
        p.add_argument("--tasks", nargs="+", default=None, help="Meta-World v3 task names (default: all four)")
        p.add_argument("--train-episodes", type=int, default=44, help="successful episodes per task for `train`")
        p.add_argument("--val-episodes", type=int, default=6, help="successful episodes per task held out (`val`)")
        p.add_argument("--size", type=int, default=None, help="frame size in pixels (square; default 96)")
        p.add_argument("--jpeg-quality", type=int, default=80, help="JPEG quality of the stored frames")
        p.add_argument("--post-success", type=int, default=5, help="steps recorded after the first success")
        p.add_argument("--max-steps", type=int, default=200, help="step cap per episode")
        p.add_argument("--drop-shadows", action="store_true",
                       help="draw DROP_SHADOWS (metaworld_common.py); the evaluation must pass it too")
        p.add_argument("--action-noise", type=float, default=0.0,
                       help="std of the Gaussian added to the executed xyz action (Meta-World units; 0 = none)")
        p.add_argument("--noise-hold", type=int, default=3, help="steps each noise draw is held for")
        p.add_argument("--noise-episodes", type=int, default=None,
                       help="train episodes per task recorded with noise (default: all, when --action-noise > 0)")

    def write_opts(p):
        p.add_argument("--out", required=True, help="data dir; the dataset goes to OUT/metaworld_demo/1.0.0")

    p = sub.add_parser("record", help="record expert episodes (Meta-World venv)")
    rec_opts(p)
    p = sub.add_parser("write", help="write the RLDS dataset with TFDS (data venv)")
    p.add_argument("--raw", required=True, help="folder written by `record`")
    write_opts(p)
    p = sub.add_parser("all", help="record, then write with --data-python")
    rec_opts(p)
    write_opts(p)
    p.add_argument("--data-python", default="venv/data/bin/python", help="python of the TFDS venv")
    return ap.parse_args()


if __name__ == "__main__":
    args = parse()
    if args.cmd in ("record", "all"):
        import metaworld_common as C

        args.tasks = args.tasks or C.DEFAULT_TASKS
        args.size = args.size or C.IMAGE_SIZE
        try:  # refuse bad noise settings before `record` replaces --raw
            ExecutionNoise(args.action_noise, args.noise_hold, 0, 0, C.DEMO_SEED)
        except ValueError as e:
            raise SystemExit(f"--action-noise / --noise-hold: {e}")
        if args.noise_episodes is None:
            args.noise_episodes = args.train_episodes if args.action_noise > 0 else 0
        cmd_record(args)
    if args.cmd == "write":
        cmd_write(args)
    if args.cmd == "all":
        subprocess.run([args.data_python, __file__, "write", "--raw", args.raw, "--out", args.out], check=True)
