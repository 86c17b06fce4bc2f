#!/usr/bin/env python3
"""Reference data pipeline timing for `videovla bench data`: the same windows built in Python with
TFDS (episode read + decode_jpeg) and the released code's torchvision resize, on the same threads.

    venv/data/bin/python scripts/bench/bench_data.py --data tests/fixtures/rlds/fractal20220817_data/0.1.0 \
        --image-key image --visits 16 --threads 2

One window per episode visit from a seeded start step, 49 frames (stride 1, clamped at the end),
256x256, frames decoded once per visit. Prints one JSON line like the Rust bench.
"""

import argparse
import json
import os
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--image-key", default="image")
    ap.add_argument("--visits", type=int, default=16)
    ap.add_argument("--num-frames", type=int, default=49)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    import numpy as np
    import tensorflow as tf
    import tensorflow_datasets as tfds
    import torch

    tf.config.threading.set_intra_op_parallelism_threads(a.threads)
    tf.config.threading.set_inter_op_parallelism_threads(a.threads)
    torch.set_num_threads(a.threads)
    import sys

    # The fixture package `fixtures` lives in scripts/, one level up.
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from fixtures.rlds import _resize_for_rectangle_crop

    b = tfds.builder_from_directory(a.data)
    skip = {"steps": {"observation": {a.image_key: tfds.decode.SkipDecoding()}}}
    rng = np.random.default_rng(a.seed)

    def visit():
        ds = b.as_dataset(split="train", shuffle_files=False, decoders=skip)
        for ep in ds:
            steps = ep["steps"].batch(10_000).get_single_element()
            imgs = steps["observation"][a.image_key].numpy()
            n = len(imgs)
            t = int(rng.integers(n))
            idx = sorted({min(t + i * a.stride, n - 1) for i in range(a.num_frames)})
            cache = {}
            for j in idx:
                x = torch.from_numpy(tf.io.decode_jpeg(imgs[j], channels=3).numpy()).permute(2, 0, 1)[None].float() / 255
                cache[j] = _resize_for_rectangle_crop(x, a.size, a.size) * 2 - 1
            frames = torch.cat([cache[min(t + i * a.stride, n - 1)] for i in range(a.num_frames)])
            yield frames

    it = iter(())
    def next_window():
        nonlocal it
        try:
            return next(it)
        except StopIteration:
            it = visit()
            return next(it)

    next_window()  # warm-up
    t0 = time.perf_counter()
    for _ in range(a.visits):
        next_window()
    s = time.perf_counter() - t0
    print(json.dumps({"bench": "data_reference", "windows": a.visits, "seconds": s,
                      "windows_per_s": a.visits / s, "threads": a.threads}))


if __name__ == "__main__":
    main()
