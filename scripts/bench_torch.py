#!/usr/bin/env python3
"""PyTorch side of `videovla bench`, and a driver that alternates both implementations.

    # a random mid-size CogVideoX VAE in the real diffusers layout (both sides load it)
    python scripts/bench_torch.py make-model --out /tmp/vae-mid
    # one PyTorch case (same flags as `videovla bench vae`); prints one JSON line per case
    python scripts/bench_torch.py vae --model /tmp/vae-mid --latents 4 --size 32 --threads 2
    # alternate candle and torch, one fresh process per (round, impl, case); ratio of medians
    python scripts/bench_torch.py compare --model /tmp/vae-mid --videovla target/release/videovla \
        --latents 4,13 --size 32 --threads 2 --rounds 3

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
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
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
    args = ap.parse_args()
    return {"make-model": make_model, "vae": bench_vae, "compare": compare}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
