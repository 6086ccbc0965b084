"""Replays frames recorded by `actor record` through `actor serve-policy` and checks that the
served actions equal the simulator actor's own on those frames.

    python replay_frames.py --frames DIR --server 127.0.0.1:50061 [--token-file F] [--tolerance 1e-5]

Prints one JSON line (frames, sessions, the largest difference, the server's median and 99th
percentile Act time) and exits 1 when an action differs by more than the tolerance.
"""

import argparse
import json
import os
import sys

import numpy as np

from lunar_grasp_client import PolicyClient, policy_pb2


def load_frames(directory):
    with open(os.path.join(directory, "frames.jsonl")) as f:
        frames = [json.loads(line) for line in f if line.strip()]
    for fr in frames:
        h, w = fr["height"], fr["width"]
        fr["depth_image"] = np.fromfile(os.path.join(directory, fr["depth"]), dtype="<f4").reshape(h, w)
        fr["color_image"] = np.fromfile(os.path.join(directory, fr["color"]), dtype="<f4").reshape(h, w, 3)
    return frames


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", required=True)
    ap.add_argument("--server", default="127.0.0.1:50061")
    ap.add_argument("--token-file")
    ap.add_argument("--tolerance", type=float, default=1e-5)
    args = ap.parse_args()
    token = open(args.token_file).read().strip() if args.token_file else None
    client = PolicyClient(args.server, token=token)
    frames = load_frames(args.frames)
    if not frames:
        sys.exit(f"{args.frames}: no frames")
    worst, mismatches, totals, sessions = 0.0, [], [], set()
    for fr in frames:
        if fr["session"] not in sessions:
            sessions.add(fr["session"])
            client.reset(fr["session"])
        reply = client.act(
            fr["session"],
            fr["depth_image"],
            (fr["fx"], fr["fy"], fr["cx"], fr["cy"]),
            fr["camera_pose"],
            fr["joint_positions"],
            fr["gripper_closed"],
            color=fr["color_image"],
        )
        expected_stack = policy_pb2.STACK_STATE_STARTED if fr["step"] == 0 else policy_pb2.STACK_STATE_CONTINUED
        diff = float(np.max(np.abs(np.array(reply.action.raw) - np.array(fr["action"]))))
        worst = max(worst, diff)
        totals.append(reply.timings.total_ms)
        if diff > args.tolerance or reply.stack != expected_stack:
            mismatches.append({"session": fr["session"], "step": fr["step"], "diff": diff,
                               "served": list(reply.action.raw), "simulator": fr["action"],
                               "stack": policy_pb2.StackState.Name(reply.stack)})
    client.close()
    print(json.dumps({
        "frames": len(frames),
        "sessions": len(sessions),
        "max_abs_diff": worst,
        "tolerance": args.tolerance,
        "mismatches": mismatches[:5],
        "server_act_ms_p50": float(np.percentile(totals, 50)),
        "server_act_ms_p99": float(np.percentile(totals, 99)),
    }))
    sys.exit(1 if mismatches else 0)


if __name__ == "__main__":
    main()
