"""The tables of docs/scaling.md from scripts/scaling.sh's JSON lines.

    python3 scripts/scaling_tables.py target/scaling.jsonl
"""

import json
import sys


def least_squares(xs, ys):
    """Coefficients c minimising sum (x . c - y)^2, by the normal equations (small systems)."""
    n = len(xs[0])
    a = [[sum(x[i] * x[j] for x in xs) for j in range(n)] + [sum(x[i] * y for x, y in zip(xs, ys))]
         for i in range(n)]
    for col in range(n):  # Gauss-Jordan with partial pivoting
        pivot = max(range(col, n), key=lambda r: abs(a[r][col]))
        a[col], a[pivot] = a[pivot], a[col]
        for r in range(n):
            if r != col:
                f = a[r][col] / a[col][col]
                a[r] = [v - f * w for v, w in zip(a[r], a[col])]
    return [a[i][n] / a[i][i] for i in range(n)]


def main(path):
    rows = [json.loads(line) for line in open(path) if line.strip()]
    by = lambda kind: [r for r in rows if r["kind"] == kind]

    print("## Frames and transports (replay bench, 4 actor threads, learner sampling)\n")
    print("| frame | bytes / transition, all frames | on the wire (frames de-duplicated) "
          "| transport | inserts/s | batches of 64 / s |")
    print("|---|---|---|---|---|---|")
    for r in by("bench"):
        print(f"| {r['frame']} | {r['transition_bytes_full']:,} | {r['transition_bytes_wire']:,} "
              f"| {r['transport']} | {r['inserts_per_sec']:,.0f} | {r['batches_per_sec']:,.0f} |")

    print("\n## The replay service's CPU (replay soak, gRPC, 20 transitions/s per actor)\n")
    print("| actors | frame | samples per insert | inserts/s | batches/s | replay CPU (% of a core) "
          "| clients' CPU | weights p99 ms | errors |")
    print("|---|---|---|---|---|---|---|---|---|")
    fit_x, fit_y = [], []
    for r in by("soak"):
        a, s = r["args"], r["summary"]
        batches = s["samples_per_sec_mean"] / a["batch_size"]
        print(f"| {a['actors']} | {a['frame']} | {a['samples_per_insert']:g} "
              f"| {s['inserts_per_sec_mean']:,.0f} | {batches:,.0f} | {s['replay_cpu_pct_mean']:.1f} "
              f"| {s['clients_cpu_pct_mean']:.0f} | {s['weights_latency_p99_ms']:.1f} | {s['errors']} |")
        if a["frame"] == "octree":
            fit_x.append([s["inserts_per_sec_mean"] / 1000.0, batches, 1.0])
            fit_y.append(s["replay_cpu_pct_mean"])
    if len(fit_x) >= 3:
        per_k_inserts, per_batch, base = least_squares(fit_x, fit_y)
        worst = max(abs(x[0] * per_k_inserts + x[1] * per_batch + x[2] * base - y)
                    for x, y in zip(fit_x, fit_y))
        print(f"\nLeast squares over the octree rows: replay CPU % = {per_k_inserts:.1f} per 1k "
              f"inserts/s + {per_batch:.3f} per batch/s + {base:.1f} (largest residual "
              f"{worst:.1f} points)")
        print(json.dumps({"per_1k_inserts_pct": per_k_inserts, "per_batch_pct": per_batch,
                          "base_pct": base, "max_residual_pct": worst}))

    print("\n## Learners and actors per preset\n")
    print("| preset | learner gradient steps/s (config's agent) | one actor, simulator + "
          "observation pipeline, steps/s |")
    print("|---|---|---|")
    actors = {r["preset"]: r for r in by("actor")}
    for r in by("learner"):
        act = actors.get(r["preset"], {})
        print(f"| {r['preset']} | {r.get('config_steps_per_sec', float('nan')):.1f} "
              f"| {act.get('steps_per_sec', float('nan')):.0f} |")


if __name__ == "__main__":
    main(sys.argv[1])
