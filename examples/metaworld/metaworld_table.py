"""The whole Meta-World comparison in one command: every checkpoint served by `videovla serve` and
evaluated closed loop by examples/metaworld/metaworld_eval.py, beside the scripted expert and the
dataset's mean action, as one table with 95% Wilson intervals (OUT/table.json, OUT/table.md).

    venv/metaworld/bin/python examples/metaworld/metaworld_table.py \\
        --model joint=runs/demo/step-3000 --model action_only=runs/demo-action-only/step-3000 \\
        --norm-stats runs/demo/step-3000/norm_stats.json --episodes 25 --out eval-table

Each `--model NAME=CHECKPOINT` gets its own server (a free port, `--unnorm-key metaworld_demo`,
the checkpoint's own sampler settings), stopped when its episodes are done. With `--samples N`
(N > 1) the server draws N chunks per request and reports their agreement; the table then also
gives, per model, the AUROC of the episode's confidence (mean over its requests) for telling
successes from failures. Placements are the evaluation seed's (see metaworld_common.EVAL_SEED),
never the demo data's.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import subprocess
import sys
import time
import urllib.request

HERE = pathlib.Path(__file__).resolve().parent


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of k successes in n trials."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def auroc(scores: list[float], labels: list[bool]) -> float | None:
    """P(score of a random success > score of a random failure), ties counting one half; None when
    one class is empty."""
    pos = [s for s, y in zip(scores, labels) if y]
    neg = [s for s, y in zip(scores, labels) if not y]
    if not pos or not neg:
        return None
    wins = sum((p > q) + 0.5 * (p == q) for p in pos for q in neg)
    return wins / (len(pos) * len(neg))


def start_server(args, ckpt: str, log: pathlib.Path):
    cmd = [args.videovla, "-q", "serve", "--checkpoint", ckpt, "--port", "0", "--unnorm-key", args.unnorm_key]
    if args.samples > 1:
        cmd += ["--samples", str(args.samples)]
    cmd += args.serve_arg
    f = open(log, "w")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=f, text=True)
    line = proc.stdout.readline()
    if "listening on" not in line:
        proc.kill()
        raise SystemExit(f"`{' '.join(cmd)}` did not start (see {log}): {line.strip()}")
    port = int(line.split("listening on ")[1].split()[0].rsplit(":", 1)[1])
    for _ in range(100):
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5).read()
            break
        except OSError:
            time.sleep(0.2)
    return proc, port


def evaluate(args, name: str, out: pathlib.Path, extra: list[str]) -> dict:
    cmd = [sys.executable, str(HERE / "metaworld_eval.py"), "--episodes", str(args.episodes),
           "--execute-first", str(args.execute_first), "--max-steps", str(args.max_steps),
           "--placement-seed", str(args.placement_seed), *(["--drop-shadows"] if args.drop_shadows else []),
           "--videos-per-task", str(args.videos_per_task), "--out", str(out), "--tasks", *args.tasks, *extra]
    print(f"== {name}: {' '.join(cmd[2:])}", flush=True)
    subprocess.run(cmd, check=True)
    return json.loads((out / "results.json").read_text())


def row(name: str, res: dict) -> dict:
    tasks = {}
    k_all = n_all = 0
    scores, labels = [], []
    imag: dict = {}
    for task, r in res["tasks"].items():
        k, n = r["successes"], r["episodes"]
        k_all, n_all = k_all + k, n_all + n
        tasks[task] = {"successes": k, "episodes": n, "rate": k / n, "wilson95": wilson(k, n)}
        for ep in r["episode_results"]:
            if "confidence_mean" in ep:
                scores.append(ep["confidence_mean"])
                labels.append(bool(ep["success"]))
            for key in ("imagined_psnr", "motion_similarity"):
                if ep.get(key) is not None:
                    imag.setdefault(key, {"success": [], "failure": []})[
                        "success" if ep["success"] else "failure"].append(ep[key])
    out = {"name": name, "tasks": tasks, "successes": k_all, "episodes": n_all,
           "rate": k_all / max(n_all, 1), "wilson95": wilson(k_all, n_all)}
    if scores:
        out["confidence_auroc"] = auroc(scores, labels)
        out["confidence_episodes"] = len(scores)
    for key, groups in imag.items():
        vals = groups["success"] + groups["failure"]
        out[key] = {"mean": sum(vals) / len(vals), "episodes": len(vals),
                    **{f"mean_{g}": (sum(v) / len(v) if v else None) for g, v in groups.items()}}
    if "latency_ms" in res:
        out["latency_ms_median"] = res["latency_ms"]["median"]
    return out


def fmt(d: dict | None, digits: int) -> str:
    if not d:
        return "—"
    part = lambda v: "—" if v is None else f"{v:.{digits}f}"  # noqa: E731
    return f"{part(d['mean'])} (succ. {part(d['mean_success'])}, fail. {part(d['mean_failure'])})"


def markdown(rows: list[dict], tasks: list[str]) -> str:
    head = ("| policy | " + " | ".join(tasks)
            + " | overall (95% Wilson) | confidence AUROC | imagined PSNR dB | motion similarity |")
    lines = [head, "|" + "---|" * (len(tasks) + 5)]
    for r in rows:
        cells = [f"{r['tasks'][t]['successes']}/{r['tasks'][t]['episodes']}" for t in tasks]
        lo, hi = r["wilson95"]
        au = r.get("confidence_auroc")
        au = "—" if au is None else f"{au:.2f} ({r['confidence_episodes']} episodes)"
        lines.append(f"| {r['name']} | " + " | ".join(cells)
                     + f" | {r['successes']}/{r['episodes']} = {r['rate']:.0%} [{lo:.0%}, {hi:.0%}] | {au}"
                     + f" | {fmt(r.get('imagined_psnr'), 1)} | {fmt(r.get('motion_similarity'), 2)} |")
    return "\n".join(lines) + "\n"


def main():
    import metaworld_common as C  # noqa: F401  (fails early outside the Meta-World venv)

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", action="append", default=[], metavar="NAME=CHECKPOINT",
                    help="a checkpoint to serve and evaluate (repeatable)")
    ap.add_argument("--norm-stats", default=None, help="norm_stats.json for the mean-action baseline (skipped without)")
    ap.add_argument("--no-expert", action="store_true", help="skip the scripted-expert row")
    ap.add_argument("--unnorm-key", default="metaworld_demo", help="dataset key of the norm stats")
    ap.add_argument("--tasks", nargs="+", default=C.DEFAULT_TASKS)
    ap.add_argument("--episodes", type=int, default=25, help="held-out placements per task")
    ap.add_argument("--execute-first", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--placement-seed", type=int, default=C.EVAL_SEED,
                    help=f"MT1 seed of the placements ({C.DEV_SEED}: development, where settings are chosen)")
    ap.add_argument("--drop-shadows", action="store_true", help="render DROP_SHADOWS (for demos recorded with them)")
    ap.add_argument("--samples", type=int, default=1, help="chunks per request (>1: confidence and its AUROC)")
    ap.add_argument("--videos-per-task", type=int, default=2,
                    help="episodes per task saved as mp4 (and, with --imagine, imagined and measured)")
    ap.add_argument("--imagine", action="store_true",
                    help="imagine each saved episode's future: PSNR against the rollout, motion similarity")
    ap.add_argument("--serve-arg", action="append", default=[], help="extra argument for `videovla serve` (repeatable)")
    ap.add_argument("--videovla", default="videovla", help="the videovla binary")
    ap.add_argument("--out", default="metaworld_table")
    args = ap.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    rows = []
    if not args.no_expert:
        rows.append(row("scripted expert", evaluate(args, "expert", out / "expert", ["--policy", "expert"])))
    if args.norm_stats:
        rows.append(row("dataset mean action", evaluate(
            args, "mean", out / "mean",
            ["--policy", "mean", "--norm-stats", args.norm_stats, "--unnorm-key", args.unnorm_key])))
    for spec in args.model:
        name, sep, ckpt = spec.partition("=")
        if not sep:
            ap.error(f"--model wants NAME=CHECKPOINT, got `{spec}`")
        (out / name).mkdir(parents=True, exist_ok=True)
        proc, port = start_server(args, ckpt, out / name / "serve.log")
        try:
            extra = ["--port", str(port), "--unnorm-key", args.unnorm_key]
            if args.imagine:
                extra += ["--imagine-checkpoint", ckpt, "--videovla", args.videovla]
            res = evaluate(args, name, out / name, extra)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
        r = row(name, res)
        r["checkpoint"] = ckpt
        rows.append(r)
    table = {"episodes_per_task": args.episodes, "execute_first": args.execute_first, "max_steps": args.max_steps,
             "samples": args.samples, "eval_seed": args.placement_seed, "rows": rows}
    (out / "table.json").write_text(json.dumps(table, indent=2))
    md = markdown(rows, args.tasks)
    (out / "table.md").write_text(md)
    print("\n" + md + f"\n{out / 'table.json'}, {out / 'table.md'}")


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    main()
