#!/usr/bin/env bash
# Regenerates the Python stubs from proto/planner.proto with grpcio-tools (its bundled compiler;
# no system protoc). Run from anywhere: clients/python/generate.sh
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
"${PYTHON:-python3}" -m grpc_tools.protoc -I "$here/../../proto" --python_out="$here/hint_client" --grpc_python_out="$here/hint_client" "$here/../../proto/planner.proto"
# The generated service module imports its sibling as a top-level module; make it package-relative.
sed -i 's/^import planner_pb2 as planner__pb2/from . import planner_pb2 as planner__pb2/' "$here/hint_client/planner_pb2_grpc.py"
