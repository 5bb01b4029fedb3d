#!/usr/bin/env bash
# The GPU figures of issue 10 in one go: a forward render of SIZE^2 rays (1M by default)
# through a POINTS-point foam (1M), then ITERATIONS training iterations at POINTS
# points on TRAIN_SIZE^2 images, each with its per-stage times. Runs on whatever device
# RADFOAM_CL_DEVICE picks (a GPU when there is one); the test suite runs it on PoCL at
# a tiny size so it cannot rot.
#
#   benchmarks/bench_gpu.sh                      # 1M points, 1000^2 rays, 100 iterations
#   POINTS=3000 SIZE=32 TRAIN_SIZE=32 ITERATIONS=2 benchmarks/bench_gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
POINTS=${POINTS:-1000000}
SIZE=${SIZE:-1000}
TRAIN_SIZE=${TRAIN_SIZE:-256}
ITERATIONS=${ITERATIONS:-100}
echo "== forward: ${POINTS} points, ${SIZE}x${SIZE} rays"
"$PYTHON" benchmarks/bench_render.py --points "$POINTS" --size "$SIZE" --repeats 3
echo "== training: ${POINTS} points, ${TRAIN_SIZE}x${TRAIN_SIZE} images, ${ITERATIONS} iterations"
"$PYTHON" benchmarks/bench_train.py --points "$POINTS" --size "$TRAIN_SIZE" \
    --iterations "$ITERATIONS"
