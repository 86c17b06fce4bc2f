#!/usr/bin/env python3
"""Build videovla's reference fixtures with the real reference implementations.

Tiny *random* models are built with the real classes (diffusers, transformers), saved with
`save_pretrained`, run on seeded inputs, and their inputs/outputs are written as safetensors
plus a JSON manifest under `tests/fixtures/<group>/`. The fixtures are committed; this script
is run by hand in a venv and never by CI:

    python3 -m venv .venv && .venv/bin/pip install -r scripts/requirements.txt
    .venv/bin/python scripts/gen_fixtures.py                 # every group
    .venv/bin/python scripts/gen_fixtures.py --only models   # one group

Each group is a module `scripts/fixtures/<group>.py` exposing `generate(out_dir, seed) -> dict`
(the manifest). Groups whose reference code is not on PyPI take its path as an option
(see `--help`).
"""

import argparse
import importlib
import json
import pathlib
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

# Group name -> module under scripts/fixtures/. Later components add themselves here.
GROUPS = ["models", "t5", "scheduler", "sampler_release", "vae", "transformer", "transformer_sincos", "transformer_release", "rlds", "pipeline", "lerobot", "lerobot_video", "lerobot_av1", "video_streams", "lerobot_stats", "augment", "optim", "robot", "train_step"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=pathlib.Path, default=HERE.parent / "tests" / "fixtures")
    ap.add_argument("--only", nargs="*", choices=GROUPS, help="groups to (re)generate (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--release-src", type=pathlib.Path, default=None,
                    help="checkout of the released VideoVLA code (for groups that run it)")
    args = ap.parse_args()

    import torch  # noqa: F401  (fail early with a clear message if the venv is missing)
    from fixtures import common

    for group in args.only or GROUPS:
        t0 = time.time()
        mod = importlib.import_module(f"fixtures.{group}")
        out = args.out / group
        out.mkdir(parents=True, exist_ok=True)
        manifest = mod.generate(out, args.seed, args)
        manifest = {"group": group, "seed": args.seed, "versions": common.versions(), **manifest}
        (out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        print(f"{group}: {size / 1e6:.2f} MB in {time.time() - t0:.1f} s -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
