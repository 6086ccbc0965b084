#!/usr/bin/env bash
# Generates the Python stubs of proto/v1/policy.proto into clients/python/generated/ (not committed):
# `lunar_grasp_client` imports them from there.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
python=${PYTHON:-$here/.venv/bin/python}
rm -rf "$here/generated"
mkdir -p "$here/generated"
"$python" -m grpc_tools.protoc -I "$here/../../proto" \
  --python_out="$here/generated" --grpc_python_out="$here/generated" v1/policy.proto
touch "$here/generated/v1/__init__.py"
echo "stubs in $here/generated/v1"
