#!/usr/bin/env python3
"""PyTorch side of `videovla bench`, and a driver that alternates both implementations.

    # a random mid-size CogVideoX VAE in the real diffusers layout (both sides load it)
    python scripts/bench/bench_torch.py make-model --out target/vae-mid
    # one PyTorch case (same flags as `videovla bench vae`); prints one JSON line per case
    python scripts/bench/bench_torch.py vae --model target/vae-mid --latents 4 --size 32 --threads 2
    # alternate candle and torch, one fresh process per (round, impl, case); ratio of medians
    python scripts/bench/bench_torch.py compare --model target/vae-mid --videovla target/release/videovla \
        --latents 4,13 --size 32 --threads 2 --rounds 3

    # one DiT training step (released engine: VideoDiffusionLoss_withact forward + backward +
    # torch.optim.AdamW) at a videovla config's sizes, and the alternating comparison with
    # `videovla bench train`
    python scripts/bench/bench_torch.py train --config configs/bench-medium.json --release-src PATH/TO/VideoVLA
    python scripts/bench/bench_torch.py compare-train --config configs/bench-medium.json \
        --release-src PATH/TO/VideoVLA --videovla target/release/videovla --threads 2 --rounds 3

Peak RSS is the process's VmHWM (reset right before the case), so it includes the model and,
for torch, the ~0.5 GiB of the imported torch wheel (`rss_before_mib` shows the baseline).
"""

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time

# Mid-size config: the real 5B VAE layout (4 blocks, temporal compression 4, latent 16) at 1/8
# of its width and 2 instead of 3 layers per block, so a 2-core CPU decodes 13 latents at 32x32
# in about a minute.
MID = dict(
    in_channels=3, out_channels=3, block_out_channels=(16, 32, 32, 64), latent_channels=16,
    layers_per_block=2, norm_num_groups=8, temporal_compression_ratio=4, sample_height=480,
    sample_width=720, scaling_factor=0.7,
)


def status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def reset_peak_rss() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def make_model(args) -> int:
    import torch
    from diffusers import AutoencoderKLCogVideoX

    torch.manual_seed(args.seed)
    vae = AutoencoderKLCogVideoX(**MID).eval()
    g = torch.Generator().manual_seed(args.seed + 1)
    with torch.no_grad():
        for name, p in vae.named_parameters():
            noise = torch.randn(p.shape, generator=g) * 0.05
            p.copy_(1.0 + noise if name.endswith("weight") and p.ndim == 1 else p + noise)
    vae.save_pretrained(args.out, safe_serialization=True)
    n = sum(p.numel() for p in vae.parameters())
    print(f"wrote {args.out} ({n / 1e6:.2f} M params)")
    return 0


def bench_vae(args) -> int:
    import torch

    torch.set_num_threads(args.threads)
    from diffusers import AutoencoderKLCogVideoX

    t0 = time.perf_counter()
    vae = AutoencoderKLCogVideoX.from_pretrained(args.model).eval()
    load_s = time.perf_counter() - t0
    for t in args.latents:
        g = torch.Generator().manual_seed(args.seed)
        z = torch.randn(1, vae.config.latent_channels, t, args.size, args.size, generator=g)
        reset_peak_rss()
        before = status_mib("VmRSS:")
        times, cpu, shape = [], [], None
        with torch.no_grad():
            for _ in range(args.warmup):
                vae.decode(z)
            for _ in range(args.repeats):
                c0, t0 = time.process_time(), time.perf_counter()
                y = vae.decode(z).sample
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                shape = list(y.shape)
        print(json.dumps({
            "impl": "torch", "case": f"decode_t{t}_{args.size}x{args.size}", "latents": t, "size": args.size,
            "out_shape": shape, "threads": torch.get_num_threads(), "device": "cpu", "dtype": "f32",
            "times_s": times, "median_s": statistics.median(times), "cpu_s": cpu, "load_s": load_s,
            "rss_before_mib": before, "peak_rss_mib": status_mib("VmHWM:"), "torch": torch.__version__,
        }), flush=True)
    return 0


def run_json(cmd: list, env: dict) -> list:
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        # Show the child's own error, not just CalledProcessError.
        tail = "\n".join(proc.stderr.strip().splitlines()[-20:])
        raise SystemExit(f"{' '.join(map(str, cmd))} failed (exit {proc.returncode}):\n{tail}")
    out = proc.stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def compare(args) -> int:
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads), OMP_NUM_THREADS=str(args.threads))
    common = ["--model", str(args.model), "--size", str(args.size), "--threads", str(args.threads)]
    results = {}
    for r in range(args.rounds):
        for t in args.latents:
            # Alternate which side goes first so drift on a noisy host hits both.
            order = ["candle", "torch"] if r % 2 == 0 else ["torch", "candle"]
            for impl in order:
                if impl == "candle":
                    cmd = [args.videovla, "-q", "bench", "vae", "--latents", str(t), *common]
                else:
                    cmd = [sys.executable, __file__, "vae", "--latents", str(t), *common]
                for rec in run_json(cmd, env):
                    results.setdefault((rec["case"], impl), []).append(rec)
                    print(f"round {r} {impl:6s} {rec['case']}: {rec['median_s']:.2f} s "
                          f"(cpu {sum(rec['cpu_s']):.2f} s), peak RSS {rec['peak_rss_mib']:.0f} MiB",
                          flush=True)
    print("\n| case | candle median (s) | torch median (s) | torch/candle | candle CPU-s | torch CPU-s "
          "| candle peak RSS | torch peak RSS |")
    print("|---|---|---|---|---|---|---|---|")
    for t in args.latents:
        case = f"decode_t{t}_{args.size}x{args.size}"
        c, p = results[(case, "candle")], results[(case, "torch")]
        cm = statistics.median(x["median_s"] for x in c)
        pm = statistics.median(x["median_s"] for x in p)
        print(f"| {case} | {cm:.2f} (min {min(x['median_s'] for x in c):.2f}) | {pm:.2f} "
              f"(min {min(x['median_s'] for x in p):.2f}) | {pm / cm:.2f}x | "
              f"{statistics.median(sum(x['cpu_s']) for x in c):.1f} | "
              f"{statistics.median(sum(x['cpu_s']) for x in p):.1f} | "
              f"{max(x['peak_rss_mib'] for x in c):.0f} MiB | {max(x['peak_rss_mib'] for x in p):.0f} MiB |")
    return 0


# The paper's optimiser (AdamW lr 1e-5, weight decay 1e-4); same constants in src/cli/bench_train.rs.
TRAIN_LR, TRAIN_WEIGHT_DECAY = 1e-5, 1e-4
# Random DiT weights for the training bench (as bench_torch_predict.DIT_STD).
TRAIN_DIT_STD = 0.02
TRAIN_ROBOT_ID = 7


def bench_train(args) -> int:
    """One training step of the released engine: `engine.forward(x0, batch)` (the released
    VideoDiffusionLoss_withact with its own randint/randn_like draws, recorded by the harness
    tape), `loss.backward()`, `torch.optim.AdamW.step()` over every DiT parameter."""
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # the `fixtures` package
    from bench_torch_predict import load_config, release_engine
    from fixtures import release_harness as h
    from fixtures.train_step import _stub_missing

    cfg = load_config(args.config)
    t0 = time.perf_counter()
    stubbed = _stub_missing(("wandb",))
    rel = h.load_release(args.release_src)
    for n in stubbed:
        del sys.modules[n]
    eng = release_engine(rel, cfg)
    h.randomize_engine_(eng, args.seed, std=TRAIN_DIT_STD, bf16_round=False)
    eng.train()
    params = list(eng.model.parameters())
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=TRAIN_LR, weight_decay=TRAIN_WEIGHT_DECAY)
    load_s = time.perf_counter() - t0

    m = cfg["model"]
    b = args.batch
    frames = (m["sample_frames"] - 1) // m["temporal_compression_ratio"] + 1
    c, hh, ww = m["out_channels"], m["sample_height"], m["sample_width"]
    g = torch.Generator().manual_seed(args.seed)
    x0 = torch.randn((b, frames, c, hh, ww), generator=g)
    batch = {
        "txt": torch.randn((b, m["max_text_seq_length"], m["text_embed_dim"]), generator=g),
        "actions": torch.randn((b, m["num_action_tokens"], m["action_dim"]), generator=g),
        "robot_ids": torch.full((b,), TRAIN_ROBOT_ID, dtype=torch.long),
        "concat_images": torch.cat([torch.randn((b, 1, c, hh, ww), generator=g),
                                    torch.zeros((b, frames - 1, c, hh, ww))], 1),
    }
    tape = h.RngTape(seed=args.seed)

    def step():
        t0 = time.perf_counter()
        with tape.active():
            loss, _ = eng(x0, dict(batch))
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        opt.zero_grad(set_to_none=True)
        tape.draws.clear()  # keep memory flat across steps
        return float(loss.detach()), (t1 - t0, t2 - t1, time.perf_counter() - t2)

    reset_peak_rss()
    before = status_mib("VmRSS:")
    for _ in range(args.warmup):
        step()
    times, cpu, losses, phases = [], [], [], []
    for _ in range(args.repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        loss, ph = step()
        losses.append(loss)
        phases.append(ph)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    med = statistics.median(times)
    tokens = m["max_text_seq_length"] + frames * (hh // m["patch_size"]) * (ww // m["patch_size"]) \
        + m["num_action_tokens"]
    print(json.dumps({
        "impl": "torch", "case": f"train_b{b}", "batch": b, "tokens": tokens,
        "params": sum(p.numel() for n, p in eng.model.named_parameters() if "position_embeddings" not in n),
        "threads": torch.get_num_threads(), "device": "cpu",
        "dtype": "f32", "times_s": times, "median_s": med, "samples_per_s": b / med, "cpu_s": cpu,
        "losses": losses, "forward_s": [p[0] for p in phases], "backward_s": [p[1] for p in phases],
        "optimizer_s": [p[2] for p in phases], "load_s": load_s, "rss_before_mib": before, "peak_rss_mib": status_mib("VmHWM:"),
        "torch": torch.__version__,
    }), flush=True)
    return 0


def compare_train(args) -> int:
    env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads), OMP_NUM_THREADS=str(args.threads))
    common = ["--config", str(args.config), "--batch", str(args.batch), "--threads", str(args.threads),
              "--repeats", str(args.repeats), "--warmup", str(args.warmup), "--seed", str(args.seed)]
    res = {"candle": [], "torch": []}
    for r in range(args.rounds):
        order = ["candle", "torch"] if r % 2 == 0 else ["torch", "candle"]
        for impl in order:
            if impl == "candle":
                cmd = [args.videovla, "-q", "bench", "train", "--json", *common]
            else:
                cmd = [sys.executable, __file__, "train", "--release-src", str(args.release_src), *common]
            for rec in run_json(cmd, env):
                res[impl].append(rec)
                print(f"round {r} {impl:6s} {rec['case']}: {rec['median_s']:.2f} s/step "
                      f"({rec['samples_per_s']:.3f} samples/s, cpu {statistics.median(rec['cpu_s']):.1f} s), "
                      f"peak RSS {rec['peak_rss_mib']:.0f} MiB; forward/backward/AdamW "
                      + "/".join(f"{statistics.median(rec.get(k, [float('nan')])):.2f}"
                                 for k in ("forward_s", "backward_s", "optimizer_s")) + " s", flush=True)
    cm = statistics.median(x["median_s"] for x in res["candle"])
    tm = statistics.median(x["median_s"] for x in res["torch"])
    print("\n| case | videovla s/step (samples/s) | torch s/step (samples/s) | speed ratio (torch/videovla time) "
          "| videovla CPU-s | torch CPU-s | videovla peak RSS | torch peak RSS |")
    print("|---|---|---|---|---|---|---|---|")
    cpu = lambda xs: statistics.median(statistics.median(x["cpu_s"]) for x in xs)  # noqa: E731
    print(f"| train_b{args.batch} | {cm:.2f} ({args.batch / cm:.3f}) | {tm:.2f} ({args.batch / tm:.3f}) | "
          f"{tm / cm:.2f}x | {cpu(res['candle']):.1f} | {cpu(res['torch']):.1f} | "
          f"{max(x['peak_rss_mib'] for x in res['candle']):.0f} MiB | "
          f"{max(x['peak_rss_mib'] for x in res['torch']):.0f} MiB |")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make-model")
    m.add_argument("--out", type=pathlib.Path, required=True)
    m.add_argument("--seed", type=int, default=0)
    for name in ("vae", "compare"):
        p = sub.add_parser(name)
        p.add_argument("--model", type=pathlib.Path, required=True)
        p.add_argument("--latents", type=lambda s: [int(x) for x in s.split(",")], default=[4, 13])
        p.add_argument("--size", type=int, default=32)
        p.add_argument("--threads", type=int, default=2)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--repeats", type=int, default=1)
        p.add_argument("--warmup", type=int, default=0)
        if name == "compare":
            p.add_argument("--videovla", default="target/release/videovla")
            p.add_argument("--rounds", type=int, default=3)
    for name in ("train", "compare-train"):
        p = sub.add_parser(name)
        p.add_argument("--config", type=pathlib.Path, default=pathlib.Path("configs/bench-medium.json"))
        p.add_argument("--release-src", type=pathlib.Path, required=True,
                       help="checkout of the released VideoVLA code")
        p.add_argument("--batch", type=int, default=1)
        p.add_argument("--threads", type=int, default=2)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--repeats", type=int, default=3)
        p.add_argument("--warmup", type=int, default=1)
        if name == "compare-train":
            p.add_argument("--videovla", default="target/release/videovla")
            p.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    return {"make-model": make_model, "vae": bench_vae, "compare": compare, "train": bench_train,
            "compare-train": compare_train}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
