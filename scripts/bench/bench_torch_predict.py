#!/usr/bin/env python3
"""PyTorch side of `videovla bench predict`: one control step (T5 -> VAE encode -> released DiT
sampler -> optional VAE decode) on random weights, and a driver that alternates both sides.

    # random weights for a config, in the real layouts (both sides load the same files):
    # released SAT DiT (dit_sat.pt, converted to our layout by `videovla convert`), transformers
    # T5 (text_encoder/), diffusers VAE (vae/, the mid-size VAE of scripts/bench/bench_torch.py),
    # the tiny sentencepiece tokenizer of the fixtures.
    python scripts/bench/bench_torch_predict.py make-bundle --config configs/bench-medium.json \
        --release-src PATH/TO/VideoVLA --out target/bench-medium
    # R control steps on the PyTorch side (prints one JSON line, like `videovla bench predict --json`)
    python scripts/bench/bench_torch_predict.py predict --bundle target/bench-medium \
        --release-src PATH/TO/VideoVLA --threads 2 --repeats 3
    # alternate videovla and torch (fresh process each), ratio of medians, markdown table
    python scripts/bench/bench_torch_predict.py compare --bundle target/bench-medium \
        --release-src PATH/TO/VideoVLA --threads 2 --rounds 3 --repeats 2

The PyTorch pipeline mirrors `src/pipeline/mod.rs` (and scripts/fixtures/pipeline.py, which
proves the two equal on the tiny config): transformers `T5EncoderModel`, the released
`resize_for_rectangle_crop` preprocessing, diffusers `AutoencoderKLCogVideoX.encode` + posterior
sample x scaling, zero-padded image latents, and the released `SATVideoDiffusionEngine_withact
.sample()` (its configured sampler, steps and dynamic CFG on a [uncond, cond] batch). All models
stay resident across control steps on both sides; loading is reported separately (`load_s`).
"""

import argparse
import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parents[1]
# bench_torch (this directory) and the fixture package `fixtures` (scripts/).
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

INSTRUCTION = "pick up the coke can from the drawer"
OBSERVATION = REPO / "assets" / "observation.png"
SPIECE = REPO / "tests" / "fixtures" / "t5" / "spiece.model"
STAGES = ("text", "vae_encode", "denoise", "vae_decode")
# Small T5 v1.1 (gated-gelu, like XXL) whose d_model matches the bench config's text_embed_dim.
T5_LAYERS, T5_HEADS, T5_D_KV, T5_D_FF, T5_VOCAB = 4, 8, 64, 1024, 512
# Random DiT weights: small enough that 8 layers keep activations finite.
DIT_STD = 0.02


def status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def load_config(path) -> dict:
    return json.loads(pathlib.Path(path).read_text())


def release_engine(rel, cfg: dict, steps: int | None = None):
    """The released engine at the videovla config's sizes (see release_harness.tiny_config)."""
    from fixtures import release_harness as h

    m, d = cfg["model"], cfg["diffusion"]
    if d.get("sampler", "dpmpp2m-sde") != "dpmpp2m-sde" or d.get("cfg", "dynamic") != "dynamic":
        raise SystemExit("the released engine runs SDE-DPM++(2M) with dynamic CFG; set those in the config")
    rcfg = h.tiny_config(
        rel, hidden_size=m["num_attention_heads"] * m["attention_head_dim"], num_heads=m["num_attention_heads"],
        num_layers=m["num_layers"], time_embed_dim=m["time_embed_dim"], text_dim=m["text_embed_dim"],
        text_length=m["max_text_seq_length"], latent_channels=m["out_channels"],
        latent_hw=(m["sample_height"], m["sample_width"]), num_frames=m["sample_frames"],
        action_length=m["num_action_tokens"], action_dim=m["action_dim"],
        num_steps=steps or d.get("num_inference_steps", 50), cfg_scale=d.get("cfg_scale", 6.0),
        cfg_exp=d.get("cfg_exp", 5.0))
    return h.build_engine(rel, rcfg)


def make_bundle(args) -> int:
    import torch
    from diffusers import AutoencoderKLCogVideoX
    from transformers import T5Config, T5EncoderModel

    from bench_torch import MID
    from fixtures import release_harness as h

    cfg = load_config(args.config)
    out = args.out.resolve()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    torch.manual_seed(args.seed)
    rel = h.load_release(args.release_src)
    eng = release_engine(rel, cfg)
    h.randomize_engine_(eng, args.seed, std=DIT_STD, bf16_round=False)
    sat = out / "dit_sat.pt"
    torch.save({"module": h.dit_state_dict(eng)}, sat)
    subprocess.run([args.videovla, "-q", "convert", "--checkpoint", str(sat), "--config", str(args.config),
                    "--output", str(out), "--force", "--text-encoder", "text_encoder",
                    "--tokenizer", "tokenizer/spiece.model", "--vae", "vae"], check=True)

    m = cfg["model"]
    t5 = T5EncoderModel(T5Config(
        vocab_size=T5_VOCAB, d_model=m["text_embed_dim"], d_kv=T5_D_KV, d_ff=T5_D_FF, num_layers=T5_LAYERS,
        num_heads=T5_HEADS, feed_forward_proj="gated-gelu", dense_act_fn="gelu_new", is_gated_act=True,
        dropout_rate=0.0, layer_norm_epsilon=1e-6, use_cache=False, tie_word_embeddings=False)).eval()
    t5.save_pretrained(out / "text_encoder", safe_serialization=True)
    (out / "tokenizer").mkdir()
    shutil.copy(SPIECE, out / "tokenizer" / "spiece.model")

    mid = dict(MID, latent_channels=cfg["vae"]["latent_channels"], scaling_factor=cfg["vae"]["scaling_factor"])
    vae = AutoencoderKLCogVideoX(**mid).eval()
    g = torch.Generator().manual_seed(args.seed + 1)
    with torch.no_grad():
        for name, p in vae.named_parameters():
            noise = torch.randn(p.shape, generator=g) * 0.05
            p.copy_(1.0 + noise if name.endswith("weight") and p.ndim == 1 else p + noise)
    vae.save_pretrained(out / "vae", safe_serialization=True)
    n = lambda mod: sum(p.numel() for p in mod.parameters()) / 1e6  # noqa: E731
    print(f"wrote {out}: DiT {n(eng.model):.1f} M, T5 {n(t5):.1f} M, VAE {n(vae):.1f} M params")
    return 0


class CaptureSampler:
    """Wraps the released sampler to keep the video latents it returns (engine.sample drops them)."""

    def __init__(self, inner):
        self.inner = inner
        self.video = None

    def __call__(self, *a, **k):
        video, actions = self.inner(*a, **k)
        self.video = video
        return video, actions


def bench_predict(args) -> int:
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from diffusers import AutoencoderKLCogVideoX
    from PIL import Image
    from transformers import T5EncoderModel, T5TokenizerFast

    from fixtures import release_harness as h
    from fixtures.pipeline import resize_for_rectangle_crop

    bundle = args.bundle.resolve()
    cfg = load_config(bundle / "config.json")
    m = cfg["model"]
    t_load = time.perf_counter()
    tok = T5TokenizerFast.from_pretrained(str(bundle / "tokenizer"))
    t5 = T5EncoderModel.from_pretrained(bundle / "text_encoder").eval()
    vae = AutoencoderKLCogVideoX.from_pretrained(bundle / "vae").eval()
    rel = h.load_release(args.release_src)
    eng = release_engine(rel, cfg, steps=args.steps)
    sd = torch.load(bundle / "dit_sat.pt", map_location="cpu", weights_only=False)["module"]
    eng.load_state_dict(sd, strict=True)
    cap = CaptureSampler(eng.sampler)
    eng.sampler = cap
    calls = [0]
    net_forward = eng.model.forward

    def counted_forward(*a, **k):
        calls[0] += 1
        return net_forward(*a, **k)

    eng.model.forward = counted_forward
    load_s = time.perf_counter() - t_load
    img = Image.open(args.image).convert("RGB")
    size = (m["sample_height"] * cfg["vae"]["spatial_compression"], m["sample_width"] * cfg["vae"]["spatial_compression"])
    frames = (m["sample_frames"] - 1) // m["temporal_compression_ratio"] + 1
    scale = cfg["vae"]["scaling_factor"]
    torch.manual_seed(args.seed)

    runs = []
    with torch.no_grad():
        for _ in range(args.repeats):
            st = {}
            calls[0] = 0
            c_total = time.process_time()
            t_total = t0 = time.perf_counter()
            ids = tok([INSTRUCTION], padding="max_length", max_length=m["max_text_seq_length"], truncation=True,
                      return_tensors="pt").input_ids
            emb = t5(ids).last_hidden_state.float()
            st["text"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            x = torch.from_numpy(np.asarray(img).copy()).permute(2, 0, 1)[None].float() / 255.0
            obs = resize_for_rectangle_crop(x, size) * 2.0 - 1.0
            dist = vae.encode(obs[:, :, None]).latent_dist
            z0 = (dist.sample() * scale).permute(0, 2, 1, 3, 4)
            concat = torch.cat([z0, torch.zeros(1, frames - 1, *z0.shape[2:])], dim=1)
            st["vae_encode"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            c, uc = h.text_conditioning(rel, eng, emb)
            c, uc = dict(c, concat=concat), dict(uc, concat=concat)
            batch = {"txt": None, "actions": torch.zeros(1, m["num_action_tokens"], m["action_dim"]).to(torch.bfloat16),
                     "robot_ids": torch.full((1,), args.robot_id, dtype=torch.long)}
            actions = eng.sample(c, uc=uc, batch_size=1, shape=tuple(concat.shape[1:]), batch=batch)
            st["denoise"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            if args.decode:
                z = (cap.video.float().permute(0, 2, 1, 3, 4) / scale)
                vae.decode(z)
                st["vae_decode"] = time.perf_counter() - t0
            else:
                st["vae_decode"] = 0.0
            st["total"] = time.perf_counter() - t_total
            st["cpu"] = time.process_time() - c_total
            if not torch.isfinite(actions.float()).all():
                print("warning: non-finite actions (random weights)", file=sys.stderr)
            runs.append(st)

    def med(k):
        return statistics.median(r[k] for r in runs)

    print(json.dumps({
        "impl": "torch", "config": cfg.get("name"), "threads": torch.get_num_threads(), "device": "cpu",
        "dtype": "f32", "steps": args.steps or cfg["diffusion"].get("num_inference_steps"), "repeats": args.repeats,
        "decode": args.decode, "latent_frames": frames, "model_calls": calls[0],
        "median_s": med("total"), "cpu_median_s": med("cpu"),
        "stages_median_s": {k: med(k) for k in STAGES}, "runs_s": runs, "load_s": load_s,
        "peak_rss_mib": status_mib("VmHWM:"), "torch": torch.__version__,
    }), flush=True)
    return 0


def run_json(cmd: list, env: dict) -> dict:
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        # Show the child's own error, not just CalledProcessError.
        tail = "\n".join(proc.stderr.strip().splitlines()[-20:])
        raise SystemExit(f"{' '.join(map(str, cmd))} failed (exit {proc.returncode}):\n{tail}")
    out = proc.stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")][-1]


def compare(args) -> int:
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads), OMP_NUM_THREADS=str(args.threads))
    common = ["--threads", str(args.threads), "--repeats", str(args.repeats), "--seed", str(args.seed)]
    if args.steps:
        common += ["--steps", str(args.steps)]
    if args.decode:
        common += ["--decode"]
    res = {"videovla": [], "torch": []}
    for r in range(args.rounds):
        # Alternate which side goes first so drift on a noisy host hits both.
        order = ["videovla", "torch"] if r % 2 == 0 else ["torch", "videovla"]
        for impl in order:
            if impl == "videovla":
                cmd = [args.videovla, "-q", "bench", "predict", "--bundle", str(args.bundle), "--json", *common]
            else:
                cmd = [sys.executable, __file__, "predict", "--bundle", str(args.bundle),
                       "--release-src", str(args.release_src), *common]
            load = os.getloadavg()[0]
            rec = run_json(cmd, env)
            rec["loadavg_before"] = load
            res[impl].append(rec)
            stg = " ".join(f"{k} {rec['stages_median_s'][k]:.2f}" for k in STAGES)
            print(f"round {r} {impl:8s}: step {rec['median_s']:.2f} s, cpu {rec['cpu_median_s']:.1f} s "
                  f"({stg}), {rec['model_calls']} DiT calls, peak RSS "
                  f"{rec['peak_rss_mib']:.0f} MiB, load {load:.1f}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))

    def mm(impl, k=None):
        xs = [x["median_s"] if k is None else x["stages_median_s"][k] for x in res[impl]]
        return statistics.median(xs)

    print("\n| stage | videovla median (s) | torch median (s) | torch/videovla |")
    print("|---|---|---|---|")
    for k in (*STAGES, None):
        v, t = mm("videovla", k), mm("torch", k)
        ratio = f"{t / v:.2f}x" if v > 0 else "-"
        print(f"| {k or 'control step'} | {v:.2f} | {t:.2f} | {ratio} |")
    print(f"| CPU-seconds per step | {statistics.median(x['cpu_median_s'] for x in res['videovla']):.1f} | "
          f"{statistics.median(x['cpu_median_s'] for x in res['torch']):.1f} | - |")
    print(f"\npeak RSS: videovla {max(x['peak_rss_mib'] for x in res['videovla']):.0f} MiB, "
          f"torch {max(x['peak_rss_mib'] for x in res['torch']):.0f} MiB")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    mb = sub.add_parser("make-bundle")
    mb.add_argument("--config", type=pathlib.Path, default=REPO / "configs" / "bench-medium.json")
    mb.add_argument("--out", type=pathlib.Path, required=True)
    mb.add_argument("--release-src", type=pathlib.Path, required=True)
    mb.add_argument("--videovla", default=str(REPO / "target" / "release" / "videovla"))
    mb.add_argument("--seed", type=int, default=0)
    for name in ("predict", "compare"):
        p = sub.add_parser(name)
        p.add_argument("--bundle", type=pathlib.Path, required=True)
        p.add_argument("--release-src", type=pathlib.Path, required=True)
        p.add_argument("--threads", type=int, default=2)
        p.add_argument("--repeats", type=int, default=3)
        p.add_argument("--steps", type=int, default=None, help="sampler steps (default: the config's)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--decode", action="store_true")
        if name == "predict":
            p.add_argument("--image", type=pathlib.Path, default=OBSERVATION)
            p.add_argument("--robot-id", type=int, default=7)
            p.add_argument("--json", action="store_true", help="accepted for symmetry; output is always JSON")
        else:
            p.add_argument("--videovla", default=str(REPO / "target" / "release" / "videovla"))
            p.add_argument("--rounds", type=int, default=3)
            p.add_argument("--out", type=pathlib.Path, default=None, help="write all records as JSON")
    args = ap.parse_args()
    return {"make-bundle": make_bundle, "predict": bench_predict, "compare": compare}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
