#!/usr/bin/env python3
"""Video decode timing for `videovla bench video`: the same MP4 decoded to RGB frames by PyAV
(what LeRobot's pyav/torchcodec decoders run: FFmpeg's libdav1d / h264 + swscale rgb24).

    # LeRobot-encoded test videos from the real RT-1 frames (lerobot's own encode_video_frames)
    venv/data/bin/python scripts/bench/bench_video.py make --out target/bench-video --frames 200
    # alternate `videovla bench video` and PyAV, same file, same thread budget
    venv/data/bin/python scripts/bench/bench_video.py compare --videovla target/release/videovla \
        --file target/bench-video/av1.mp4 --threads 2 --rounds 3

Prints one JSON line per run and a summary line with the ratio of medians (PyAV s / videovla s).
"""

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # the `fixtures` package
from fixtures.samples import SAMPLES  # noqa: E402  ($OXE_SAMPLES)


def make(a):
    from PIL import Image
    from lerobot.datasets.video_utils import encode_video_frames

    src = []
    for ep in ["rt1/1", "rt1/6"]:
        src += sorted((pathlib.Path(a.samples) / ep / "frames").glob("*.jpg"))
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        for i in range(a.frames):
            Image.open(src[i % len(src)]).convert("RGB").save(pathlib.Path(d) / f"frame-{i:06d}.png")
        for name, vcodec in [("av1", "libsvtav1"), ("h264", "h264")]:
            # LeRobot's defaults: g=2, crf=30, yuv420p.
            encode_video_frames(d, out / f"{name}.mp4", fps=a.fps, vcodec=vcodec, overwrite=True)
    print(json.dumps({"made": [str(out / "av1.mp4"), str(out / "h264.mp4")], "frames": a.frames}))


def run_pyav(file, threads, repeats):
    import av

    def decode():
        n = 0
        with av.open(str(file)) as c:
            st = c.streams.video[0]
            st.codec_context.thread_count = threads
            for fr in c.decode(st):
                fr.to_ndarray(format="rgb24")
                n += 1
            name = st.codec_context.codec.name
        return n, name

    decode()
    times, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        n, name = decode()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    s = sorted(times)[len(times) // 2]
    return {"bench": "video", "impl": "pyav", "decoder": name, "av": av.__version__, "file": str(file),
            "threads": threads, "frames": n, "seconds": s, "seconds_all": times,
            "cpu_seconds": sorted(cpu)[len(cpu) // 2], "frames_per_s": n / s}


def compare(a):
    import os
    ours, ref = [], []
    for r in range(a.rounds):
        env = dict(os.environ, RAYON_NUM_THREADS=str(a.threads))
        line = subprocess.run([a.videovla, "-q", "bench", "video", "--file", a.file,
                               "--repeats", str(a.repeats)], check=True, capture_output=True,
                              text=True, env=env).stdout.strip().splitlines()[-1]
        o = json.loads(line)
        print(json.dumps(o), flush=True)
        p = run_pyav(a.file, a.threads, a.repeats)
        print(json.dumps(p), flush=True)
        ours.append(o["seconds"])
        ref.append(p["seconds"])
    med = lambda v: sorted(v)[len(v) // 2]
    print(json.dumps({"summary": "video", "file": a.file, "rounds": a.rounds, "videovla_s": med(ours),
                      "pyav_s": med(ref), "speed_ratio_pyav_over_videovla": med(ref) / med(ours)}))


def main():
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("--out", required=True)
    m.add_argument("--frames", type=int, default=200)
    m.add_argument("--fps", type=int, default=10)
    m.add_argument("--samples", default=str(SAMPLES))
    r = sub.add_parser("run")
    r.add_argument("--file", required=True)
    r.add_argument("--threads", type=int, default=2)
    r.add_argument("--repeats", type=int, default=3)
    c = sub.add_parser("compare")
    c.add_argument("--videovla", required=True)
    c.add_argument("--file", required=True)
    c.add_argument("--threads", type=int, default=2)
    c.add_argument("--repeats", type=int, default=3)
    c.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    if a.cmd == "make":
        make(a)
    elif a.cmd == "run":
        print(json.dumps(run_pyav(a.file, a.threads, a.repeats)))
    else:
        compare(a)


if __name__ == "__main__":
    sys.exit(main())
