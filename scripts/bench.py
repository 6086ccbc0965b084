#!/usr/bin/env python3
"""Reruns every performance row of the README against its peer at its best, alternated in one
run (ours, peer, ours, peer, ... for --rounds rounds), and prints the rows in the README's form
with the machine and the date. Run by scripts/bench.sh, which installs the peers first; run it on
an otherwise idle machine (nothing else training or building).

    python3 scripts/bench.py [--rounds 3] [--only sim,tqc,octree,replay_shm,replay_grpc] [--json F]

Peers: PyBullet 3.2.7 (simulator), sb3-contrib 2.9.2 (TQC gradient steps), ocnn 2.3.3 (octree
extractor; the faster of its CPU convolution methods per figure), Reverb 0.14 (replay). Each
figure is the median of the rounds with the range beside it; a ratio is per alternated pair.
"""
import argparse
import datetime
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release")
VENV = os.path.join(ROOT, ".bench")


def py(venv):
    return os.path.join(VENV, venv, "bin", "python")


def run_json(cmd, env=None):
    """Runs `cmd`, returns the last JSON object line of its stdout."""
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({out.returncode}): {out.stderr[-2000:]}")
    for line in reversed(out.stdout.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    # Multi-line JSON (--json pretty-printed).
    return json.loads(out.stdout[out.stdout.index("{"):])


def quiet_env():
    env = dict(os.environ)
    env["RUST_LOG"] = "error"
    return env


def sb3_steps_per_sec():
    out = subprocess.run([py("sb3"), "scripts/sb3_tqc_bench.py", "300"], cwd=ROOT,
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"sb3_tqc_bench.py failed: {out.stderr[-2000:]}")
    return float(re.search(r"([0-9.]+) steps/s", out.stdout).group(1))


class Row:
    def __init__(self, name, unit, higher_is_better=True):
        self.name, self.unit, self.higher = name, unit, higher_is_better
        self.ours, self.peer = [], []

    def ratio(self):
        pairs = [o / p if self.higher else p / o for o, p in zip(self.ours, self.peer) if o and p]
        return pairs


def fmt_range(xs, digits):
    if not xs:
        return "-"
    med = statistics.median(xs)
    return f"{med:,.{digits}f} ({min(xs):,.{digits}f}–{max(xs):,.{digits}f})"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--only", default="sim,tqc,octree,replay_shm,replay_grpc")
    ap.add_argument("--json", help="also write every measurement here")
    args = ap.parse_args()
    only = set(args.only.split(","))
    env = quiet_env()
    octrees = os.path.join(tempfile.mkdtemp(prefix="lg-bench-"), "octrees.json")
    if "octree" in only:
        subprocess.run([f"{BIN}/learner", "bench", "--dump-octrees", octrees], cwd=ROOT,
                       check=True, capture_output=True, env=env)

    rows = {
        "sim": Row("simulator, full pipeline (physics, IK, render, point cloud, octree), one thread",
                   "agent steps/s"),
        "tqc": Row("TQC flat gradient steps, [512, 512], batch 64", "steps/s"),
        "octree_f": Row("octree extractor, 128 octrees, forward", "ms", higher_is_better=False),
        "octree_fb": Row("octree extractor, 128 octrees, forward + backward", "ms",
                         higher_is_better=False),
        "octree_tqc": Row("octree TQC gradient step, batch 64", "steps/s"),
        "replay_shm": Row("replay, iceoryx2, 4 actors + learner", "transitions/s"),
        "replay_shm_b": Row("replay, iceoryx2, 4 actors + learner: batches of 64", "batches/s"),
        "replay_grpc": Row("replay, gRPC, 4 actors + learner", "transitions/s"),
        "replay_grpc_b": Row("replay, gRPC, 4 actors + learner: batches of 64", "batches/s"),
    }
    raw = []
    for r in range(args.rounds):
        print(f"round {r + 1} of {args.rounds}", file=sys.stderr)
        if "sim" in only:
            ours = run_json([f"{BIN}/actor", "bench", "--steps", "1000", "--json"], env)
            peer = run_json([py("pybullet"), "scripts/pybullet_sim_bench.py", "--steps", "1000"])
            rows["sim"].ours.append(ours["steps_per_sec"])
            rows["sim"].peer.append(peer["steps_per_sec"])
            raw += [("sim", ours, peer)]
        if "tqc" in only or "octree" in only:
            ours = run_json([f"{BIN}/learner", "bench", "--json"] +
                            ([] if "octree" in only else ["--octree-steps", "0"]), env)
            raw += [("learner", ours, None)]
            if "tqc" in only:
                rows["tqc"].ours.append(ours["flat_steps_per_sec"])
                rows["tqc"].peer.append(sb3_steps_per_sec())
            if "octree" in only:
                methods = [run_json([py("sb3"), "scripts/ocnn_octree_bench.py", octrees,
                                     "--method", m]) for m in ("block_gemm", "explicit_gemm")]
                raw += [("ocnn", None, methods)]
                rows["octree_f"].ours.append(ours["octree_forward_ms"])
                rows["octree_f"].peer.append(min(m["forward_ms"] for m in methods))
                rows["octree_fb"].ours.append(ours["octree_forward_backward_ms"])
                rows["octree_fb"].peer.append(min(m["forward_backward_ms"] for m in methods))
                rows["octree_tqc"].ours.append(ours["octree_steps_per_sec"])
        for kind, key in (("iceoryx2", "replay_shm"), ("grpc", "replay_grpc")):
            if key not in only:
                continue
            ours = run_json([f"{BIN}/replay", "bench", "--transport", kind, "--actors", "4",
                             "--seconds", "6", "--json"], env)
            peer = run_json([py("reverb"), "scripts/reverb_bench.py", "--seconds", "6",
                             "--actors", "4", "--bytes", str(ours["transition_bytes_full"])])
            rows[key].ours.append(ours["inserts_per_sec"])
            rows[key].peer.append(peer["inserts_per_sec"])
            rows[key + "_b"].ours.append(ours["batches_per_sec"])
            rows[key + "_b"].peer.append(peer["batches_per_sec"])
            raw += [(key, ours, peer)]

    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")),
               platform.processor())
    flags = open("/proc/cpuinfo").read()
    isa = "AVX-512" if "avx512f" in flags else ("AVX2" if "avx2" in flags else "no AVX2")
    machine = f"{os.cpu_count()} vCPUs {cpu} ({isa})"
    today = datetime.date.today().isoformat()
    print(f"\nmachine: {machine}; {today}; medians of {args.rounds} alternated rounds (range)\n")
    print("| what | ours | peer at its best | ratio per pair | date, machine |")
    print("|---|---|---|---|---|")
    peers = {"sim": "PyBullet 3.2.7 (TINY renderer)", "tqc": "sb3-contrib 2.9.2",
             "octree_f": "ocnn 2.3.3", "octree_fb": "ocnn 2.3.3", "octree_tqc": "",
             "replay_shm": "Reverb 0.14", "replay_shm_b": "Reverb 0.14",
             "replay_grpc": "Reverb 0.14", "replay_grpc_b": "Reverb 0.14"}
    for key, row in rows.items():
        if not row.ours:
            continue
        digits = 1 if row.unit in ("ms", "steps/s") else 0
        peer = f"{peers[key]}: {fmt_range(row.peer, digits)}" if row.peer else "–"
        ratio = fmt_range(row.ratio(), 1) + "×" if row.peer else "–"
        print(f"| {row.name} | **{fmt_range(row.ours, digits)} {row.unit}** | {peer} | {ratio} | "
              f"{today}, {machine} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine, "date": today, "rounds": args.rounds,
                       "rows": {k: {"ours": r.ours, "peer": r.peer} for k, r in rows.items()},
                       "raw": raw}, f, indent=1)


if __name__ == "__main__":
    main()
