#!/usr/bin/env bash
# A Ray cluster of two nodes on this machine: a head of 1 CPU and a second node of 1 CPU, each
# on its own ports; `python -m experiments.ray_cluster` then runs DAgger and the tiny study on
# this machine's process pool and on that cluster and compares them (see that module); the
# cluster is stopped again at the end, also after an error or Ctrl-C.
#
#   experiments/ray_cluster.sh [WORK [OUT [ARGS...]]]   # defaults: /tmp/ocdrive-ray-demo, experiments/results/scale-out;
#                                                       # ARGS go to experiments.ray_cluster (e.g. --only dagger)
#
# Run it from the checkout with its virtual environment active (pip install -e ".[ray]").
# Ray gives a node the machine's own address even when told 127.0.0.1 (ray start rewrites the
# loopback address to it), so the nodes find each other at this machine's address, which the
# kernel delivers on the loopback device. On real machines the second `ray start` runs on the
# other machine with the head's address (docs/scale-out.md).
set -euo pipefail
WORK=${1:-/tmp/ocdrive-ray-demo}
OUT=${2:-experiments/results/scale-out}
TMP=/tmp/ocdrive-ray      # this cluster's session files, apart from /tmp/ray (Ray's own ray.init() calls look there)
export RAY_USAGE_STATS_ENABLED=0

stop() {
    # this cluster's processes only, by id (their command lines name $TMP or its head's port);
    # `ray stop` would stop every Ray instance of the machine
    local pids
    pids=$(ps -eo pid=,args= | grep -E -- "$TMP/|--temp-dir=$TMP|--address=[^ ]*:6390( |$)" | grep -v grep \
           | awk '{print $1}' || true)
    if [ -n "$pids" ]; then
        kill $pids 2>/dev/null || true
        sleep 5
        kill -9 $pids 2>/dev/null || true
    fi
}
trap stop EXIT

ray start --head --port=6390 --node-manager-port=6391 --object-manager-port=6392 \
    --min-worker-port=10100 --max-worker-port=10199 --ray-client-server-port=10001 \
    --dashboard-agent-listen-port=52390 --dashboard-agent-grpc-port=52391 --metrics-export-port=52392 \
    --runtime-env-agent-port=52393 --num-cpus=1 --object-store-memory=200000000 --include-dashboard=false \
    --disable-usage-stats --temp-dir=$TMP
ray start --address=127.0.0.1:6390 --node-manager-port=6393 --object-manager-port=6394 \
    --min-worker-port=10200 --max-worker-port=10299 \
    --dashboard-agent-listen-port=52394 --dashboard-agent-grpc-port=52395 --metrics-export-port=52396 \
    --runtime-env-agent-port=52397 --num-cpus=1 --object-store-memory=200000000 --disable-usage-stats
ray status --address=127.0.0.1:6390
python -m experiments.ray_cluster --address 127.0.0.1:6390 --work "$WORK" --out "$OUT" "${@:3}"
