#!/usr/bin/env bash
# The CUDA check of issue #18 part 4, for a bare, offline GPU machine (python3 with PyTorch 2.11,
# no Rust): runs from the repository root with the bundle scripts/cuda_bundle.sh built.
#   1. `learner --device cuda bench --json`
#   2. the thesis baseline's first minutes with the learner on the GPU, fed by real actors
#      (configs/cuda_check.toml through `lunar-grasp train`, stopped after $TRAIN_SECONDS)
#   3. from both, the projected wall time of the thesis' 500k-step run on this GPU.
# Writes $OUT (default /tmp/cuda-check): summary.txt, cuda_check.json, bench.json and logs.tar.gz
# (bench and train output, status samples, GPU utilisation, the processes' logs).
# Says "CANNOT RUN: <why>" and exits 2 when the machine or the bundle is not what it needs.
#
# Here (no GPU), LG_CHECK_DEVICE=cpu runs the same steps on the CPU to test the script, and
# LG_TORCH_LIB names the libtorch folder when python3 cannot import that torch.
set -uo pipefail
cd "$(dirname "$0")/.."

BUNDLE=${BUNDLE:-.cuda-bundle}
OUT=${OUT:-/tmp/cuda-check}
DEVICE=${LG_CHECK_DEVICE:-cuda}
TRAIN_SECONDS=${TRAIN_SECONDS:-240}
ACTORS=${ACTORS:-12}
THESIS_STEPS=500000
mkdir -p "$OUT"
summary=$OUT/summary.txt
: > "$summary"
say() { echo "$*" | tee -a "$summary"; }
cannot() { say "CANNOT RUN: $*"; exit 2; }
failed() { say "FAILED: $*"; exit 1; }

# Preflight: the bundle, a GPU, the libtorch the bundle was built against.
[ -x "$BUNDLE/bin/learner" ] ||
  cannot "no bundle at $BUNDLE (build it on a CPU machine with network: bash scripts/cuda_bundle.sh, then carry .cuda-bundle)"
say "bundle: $(tr '\n' ';' < "$BUNDLE/BUILD")"
built_for=$(sed -n 's/^torch //p' "$BUNDLE/BUILD")
if [ "$DEVICE" != cpu ]; then
  command -v nvidia-smi >/dev/null || cannot "nvidia-smi not found: no NVIDIA driver on this machine"
  gpu=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | head -1)
  [ -n "$gpu" ] && ! grep -qi 'fail\|error' <<<"$gpu" || cannot "nvidia-smi sees no GPU: $gpu"
  say "gpu: $gpu"
fi
if [ -n "${LG_TORCH_LIB:-}" ]; then
  torch_lib=$LG_TORCH_LIB
  torch_version=$(sed -n "s/^__version__ = '\(.*\)'/\1/p" "$torch_lib/../version.py" 2>/dev/null)
else
  torch_lib=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))' 2>/dev/null) ||
    cannot "python3 cannot import torch (the bundle loads the libtorch of python3's PyTorch)"
  torch_version=$(python3 -c 'import torch; print(torch.__version__)')
fi
[ "$torch_version" = "$built_for" ] ||
  cannot "the bundle was built against torch $built_for, this machine has ${torch_version:-none} (rebuild: TORCH_VERSION=... bash scripts/cuda_bundle.sh)"
export LD_LIBRARY_PATH=$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
missing=$(ldd "$BUNDLE/bin/learner" | grep 'not found')
[ -z "$missing" ] || cannot "libraries the learner needs are missing: $missing"
say "libtorch: $torch_version in $torch_lib; device: $DEVICE; $(nproc) CPUs"

# 1. The learner's benchmark on the device.
bin=$BUNDLE/bin
timeout 180 "$bin/learner" --device "$DEVICE" bench --steps 500 --octree-steps 200 --json \
  > "$OUT/bench.json" 2> "$OUT/bench.log" ||
  failed "learner --device $DEVICE bench exited $? (last lines of $OUT/bench.log: $(tail -3 "$OUT/bench.log" | tr '\n' ' '))"
say "bench: $(cat "$OUT/bench.json")"

# 2. The thesis baseline with the learner on the device, fed by $ACTORS actors (iceoryx2, else gRPC).
run_dir=runs/cuda-check
rm -rf "$run_dir"
status() { "$bin/lunar-grasp" status --run "$run_dir" --json 2>/dev/null | tr -d '\n'; }
if [ "$DEVICE" != cpu ]; then
  nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 5 > "$OUT/gpu.csv" 2>&1 &
  smi=$!
fi
ms() { echo $(($(date +%s%N) / 1000000)); }
env_steps() { sed -n 's/.*"global_env_steps": *\([0-9]*\).*/\1/p' <<<"$1"; }
# train TRANSPORT: the run for $TRAIN_SECONDS, one SIGTERM then (the launcher stops actors,
# learner and replay in order: exit status 143), SIGKILL 90 s later; returns 3 when no
# environment step arrived within a minute (a transport that does not work here).
train() {
  rm -rf "$run_dir"
  started=$(ms)
  "$bin/lunar-grasp" train --config configs/cuda_check.toml --actors "$ACTORS" --device "$DEVICE" \
    --transport "$1" > "$OUT/train.log" 2>&1 &
  local pid=$! stopping= s elapsed
  : > "$OUT/status.jsonl"
  while kill -0 "$pid" 2>/dev/null; do
    sleep 5
    s=$(status)
    elapsed=$(($(ms) - started))
    [ -n "$s" ] && echo "{\"t_ms\": $elapsed, \"status\": $s}" >> "$OUT/status.jsonl"
    if [ -z "$stopping" ] && [ "$elapsed" -ge 60000 ] && [ "$(env_steps "$s")" = 0 -o -z "$s" ]; then
      kill -TERM "$pid"; wait "$pid"; return 3
    fi
    [ -z "$stopping" ] && [ "$elapsed" -ge $((TRAIN_SECONDS * 1000)) ] && stopping=1 && kill -TERM "$pid"
    [ "$elapsed" -ge $(((TRAIN_SECONDS + 90) * 1000)) ] && kill -KILL "$pid"
  done
  wait "$pid"
}
transport=${TRANSPORT:-iceoryx2}
train $transport
train_rc=$?
if [ "$train_rc" = 3 ] && [ "$transport" = iceoryx2 ]; then
  say "warning: no environment step over iceoryx2 within a minute (see logs/train-iceoryx2.log); again over gRPC"
  mv "$OUT/train.log" "$OUT/train-iceoryx2.log"
  transport=grpc
  train $transport
  train_rc=$?
fi
say "transport: $transport"
[ -n "${smi:-}" ] && kill "$smi" 2>/dev/null
[ "$train_rc" = 0 ] || [ "$train_rc" = 143 ] ||
  say "warning: lunar-grasp train exited $train_rc (see $OUT/train.log)"
mkdir -p "$OUT/logs"
for f in "$run_dir"/logs/*.log; do
  [ -f "$f" ] && tail -c 2000000 "$f" > "$OUT/logs/$(basename "$f")"
done

# 3. Rates and the projection.
python3 - "$OUT" "$THESIS_STEPS" "$TRAIN_SECONDS" <<'PY' | tee -a "$summary"
import json, sys
out, steps, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
bench = json.load(open(f"{out}/bench.json"))
rows = [json.loads(l) for l in open(f"{out}/status.jsonl") if l.strip()]
for r in rows:
    r["t"] = r["t_ms"] / 1000
learning = [r for r in rows if r["status"]["gradient_steps"] > 0]
result = {"bench": bench, "train_seconds": seconds, "status_samples": len(rows)}
if len(learning) >= 3:
    # From the first sample with gradient steps to the last: steady TQC, warm-up excluded.
    a, b = learning[0], learning[-1]
    dt = b["t"] - a["t"]
    grad = (b["status"]["gradient_steps"] - a["status"]["gradient_steps"]) / dt
    env = (b["status"]["global_env_steps"] - a["status"]["global_env_steps"]) / dt
    warm = a["t"]
    result.update({
        "gradient_steps": b["status"]["gradient_steps"],
        "env_steps": b["status"]["global_env_steps"],
        "live_actors": b["status"]["live_actors"],
        "end_to_end_gradient_steps_per_sec": grad,
        "end_to_end_env_steps_per_sec": env,
        "seconds_to_first_gradient_step": warm,
        "rate_limiter": b["status"]["rate_limiter"],
    })
    # The thesis run: 20k random steps at the actors' rate, then one TQC step per env step.
    warm_rate = a["status"]["global_env_steps"] / max(warm, 1e-9)
    hours = (20000 / warm_rate + (steps - 20000) / grad) / 3600
    result["projected_thesis_run_hours"] = hours
    print(f"end to end: {result['gradient_steps']} gradient steps, {grad:.1f} gradient steps/s, "
          f"{env:.1f} env steps/s ({result['live_actors']} actors) over the last {dt:.0f} s")
    print(f"projected thesis run ({steps} steps) on this machine: {hours:.2f} h (target <= 1 h)")
else:
    print(f"FAILED: the training run made no gradient steps in {seconds:.0f} s "
          f"({len(rows)} status samples; see train.log and learner.log)")
bench_rate = bench.get("octree_steps_per_sec")
if bench_rate:
    result["projected_thesis_run_hours_learner_alone"] = steps / bench_rate / 3600
    print(f"learner alone (bench octree_steps_per_sec {bench_rate:.1f}): "
          f"{steps / bench_rate / 3600:.2f} h for {steps} gradient steps")
json.dump(result, open(f"{out}/cuda_check.json", "w"), indent=1)
PY
mv "$OUT"/{bench.log,train*.log,status.jsonl} "$OUT/logs/"; [ -f "$OUT/gpu.csv" ] && mv "$OUT/gpu.csv" "$OUT/logs/"
tar -czf "$OUT/logs.tar.gz" -C "$OUT" logs && rm -rf "$OUT/logs"
grep -q '^FAILED' "$summary" && exit 1
exit 0
