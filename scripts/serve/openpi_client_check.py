#!/usr/bin/env python3
"""Checks a running `videovla serve` with the unmodified openpi-client package (loopback only).

    videovla serve --checkpoint assets/tiny-videovla --unnorm-key fractal20220817_data --port 8765 &
    venv/serve/bin/python scripts/serve/openpi_client_check.py --port 8765

Sends --requests observations from --clients concurrent WebsocketClientPolicy clients, then the
malformed messages listed in MALFORMED on raw connections (each must get an error text frame and
close 1011), then checks the server still answers correctly. Prints one JSON summary line.
"""

import argparse
import ipaddress
import json
import pathlib
import threading
import time

import numpy as np
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client import websocket_client_policy
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parents[2]


def observation(img, seed=None):
    obs = {"observation/image": img, "prompt": "pick up the coke can"}
    if seed is not None:
        obs["seed"] = seed
    return obs


def check_reply(r, horizon, dim):
    a = r["actions"]
    assert isinstance(a, np.ndarray), f"actions is {type(a)}, not an ndarray (bin keys?)"
    assert a.dtype == np.float32 and a.shape == (horizon, dim), (a.dtype, a.shape)
    assert np.isfinite(a).all()
    assert "infer_ms" in r["server_timing"]
    return a


def malformed(img):
    h, w, _ = img.shape
    pack = msgpack_numpy.packb
    cases = [
        ("bad msgpack", b"\xc1\x00\x01"),
        ("truncated msgpack", pack(observation(img))[:100]),
        ("not a map", pack([1, 2, 3])),
        ("wrong dtype f32", pack(observation(img.astype(np.float32)))),
        ("wrong dtype i64", pack(observation(img.astype(np.int64)))),
        ("missing image", pack({"prompt": "x"})),
        ("missing prompt", pack({"observation/image": img})),
        ("empty prompt", pack({"observation/image": img, "prompt": ""})),
        ("prompt not str", pack({"observation/image": img, "prompt": 3})),
        ("image 2-D", pack({"observation/image": img[..., 0], "prompt": "x"})),
        ("image CHW", pack({"observation/image": np.ascontiguousarray(img.transpose(2, 0, 1)), "prompt": "x"})),
        ("image tiny", pack({"observation/image": img[:4, :4], "prompt": "x"})),
        ("image not array", pack({"observation/image": "abc", "prompt": "x"})),
        ("seed negative", pack({**observation(img), "seed": -1})),
        ("seed float", pack({**observation(img), "seed": 1.5})),
        ("robot_id huge", pack({**observation(img), "robot_id": 1 << 30})),
        ("unknown unnorm_key", pack({**observation(img), "unnorm_key": "nope"})),
        ("data too short", pack(observation(img))[:-1]),
        ("text frame", "hello"),
        ("50 MB frame", b"\x80" * (50 << 20)),
    ]
    del h, w
    return cases


def expect_error(uri, name, payload):
    with websockets.sync.client.connect(uri, compression=None, max_size=None, open_timeout=30) as ws:
        ws.recv(timeout=30)  # metadata
        try:
            ws.send(payload)
            text = ws.recv(timeout=60)
        except websockets.exceptions.ConnectionClosed as e:
            code = e.rcvd.code if e.rcvd else None
            return {"case": name, "text": None, "close": code}
        assert isinstance(text, str), f"{name}: expected an error text frame, got {type(text)}"
        try:
            ws.recv(timeout=30)
            raise AssertionError(f"{name}: connection not closed after the error")
        except websockets.exceptions.ConnectionClosed as e:
            code = e.rcvd.code if e.rcvd else None
        return {"case": name, "text": text[:120], "close": code}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--image", default=str(ROOT / "assets" / "observation.png"))
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--clients", type=int, default=4)
    args = ap.parse_args()
    if not ipaddress.ip_address(args.host).is_loopback:
        raise SystemExit("this check only talks to a loopback address")
    img = np.asarray(Image.open(args.image).convert("RGB"), dtype=np.uint8)

    ref = websocket_client_policy.WebsocketClientPolicy(args.host, args.port)
    meta = ref.get_server_metadata()
    horizon, dim = meta["action_horizon"], meta["action_dim"]
    want = check_reply(ref.infer(observation(img, seed=1)), horizon, dim)

    errors, per_client = [], args.requests // args.clients
    latencies = []

    def client():
        try:
            p = websocket_client_policy.WebsocketClientPolicy(args.host, args.port)
            for _ in range(per_client):
                t = time.perf_counter()
                a = check_reply(p.infer(observation(img, seed=1)), horizon, dim)
                latencies.append(time.perf_counter() - t)
                assert np.array_equal(a, want), "same seed, different chunk"
        except Exception as e:  # noqa: BLE001
            errors.append(repr(e))

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(args.clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    wall = time.perf_counter() - t0

    uri = f"ws://{args.host}:{args.port}"
    bad = [expect_error(uri, n, p) for n, p in malformed(img)]
    # An over-limit frame is refused at the websocket layer: the server drops that connection
    # (it stops reading mid-frame, so the client may see a reset instead of a close frame).
    not_1011 = [b for b in bad if b["close"] != 1011 and not b["case"].endswith("MB frame")]

    fresh = websocket_client_policy.WebsocketClientPolicy(args.host, args.port)
    after = check_reply(fresh.infer(observation(img, seed=1)), horizon, dim)
    summary = {
        "metadata": meta,
        "requests": per_client * args.clients,
        "clients": args.clients,
        "client_errors": errors,
        "wall_s": round(wall, 2),
        "median_latency_ms": round(1e3 * float(np.median(latencies)), 1) if latencies else None,
        "malformed": len(bad),
        "malformed_not_1011": not_1011,
        "serving_after": bool(np.array_equal(after, want)),
        "actions_dtype_shape": [str(want.dtype), list(want.shape)],
    }
    print(json.dumps(summary))
    ok = not errors and not not_1011 and summary["serving_after"]
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
