#!/usr/bin/env bash
# The Python client against a real `actor serve-policy` (CI): frames recorded by the simulator
# actor (`actor record`) replayed through the server must give the simulator actor's actions,
# a robot without the token is refused, and the server stops cleanly on SIGTERM.
# Needs the release binaries (cargo build --release --workspace --all-targets).
# LG_POLICY_CONFIG picks the config (default configs/octree_e2e.toml; configs/vision_fast.toml
# for the perception network's path).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
cd "$root"
config=${LG_POLICY_CONFIG:-configs/octree_e2e.toml}
bin=target/release
work=$(mktemp -d)
server_pid=
cleanup() {
  [ -n "$server_pid" ] && kill "$server_pid" 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT

bash clients/python/setup.sh
"$bin/learner" init-policy --config "$config" --seed 3 --out "$work/policy.safetensors" >/dev/null
"$bin/actor" --config "$config" record --checkpoint "$work/policy.safetensors" \
  --episodes 2 --steps 12 --seed 4100 --out "$work/frames"
head -c 48 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$work/robot.token"
chmod 600 "$work/robot.token"
port=$((20000 + RANDOM % 20000))
LUNAR_GRASP_ROBOT_TOKEN_FILE="$work/robot.token" "$bin/actor" --config "$config" serve-policy \
  --checkpoint "$work/policy.safetensors" --listen "127.0.0.1:$port" 2> "$work/server.log" &
server_pid=$!

py=clients/python/.venv/bin/python
export PYTHONPATH=clients/python
# Waits for the server (it loads the policy first), then checks that a wrong token is refused.
"$py" - "$port" <<'PY'
import sys, time, grpc
from lunar_grasp_client import PolicyClient
addr = f"127.0.0.1:{sys.argv[1]}"
for _ in range(300):
    try:
        PolicyClient(addr, token="not-the-token", timeout_s=1).describe()
        sys.exit("a wrong token was accepted")
    except grpc.RpcError as e:
        if e.code() == grpc.StatusCode.UNAUTHENTICATED:
            print("wrong token: UNAUTHENTICATED")
            break
        time.sleep(0.2)
else:
    sys.exit("the server did not come up")
PY
"$py" clients/python/replay_frames.py --frames "$work/frames" --server "127.0.0.1:$port" \
  --token-file "$work/robot.token"
kill -TERM "$server_pid"
wait "$server_pid" || { echo "serve-policy exited badly on SIGTERM:" >&2; tail -20 "$work/server.log" >&2; exit 1; }
server_pid=
echo "python client: ok ($config)"
