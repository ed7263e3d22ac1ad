#!/usr/bin/env bash
# Run the benchmarks on the GPU machine (Python 3.12 + torch there; no bpy, no network).
# The tree that travels is capped at 64 MiB, so the Warp package (warp/ + dist-info, tar | xz -9,
# 101 MB) travels in two ignored folders beside the other cp312 wheels, one folder per
# consecutive call while the machine stays warm (each is copied to /root, outside the repo copy):
#   step A: copy .whlA + .assets, install the non-Warp wheels   (carry .whlA .assets)
#   step B: copy .whlB, unpack Warp, physics benchmark           (carry .whlB)
#   bench NAME [ARGS]: the ground-truth harness on the copied assets, results_NAME.json/.md to $OUT
set -uo pipefail
step=$1; shift
W=/root/amwheels; SITE=/root/amsite; A=/root/amassets
mkdir -p "$W" "$SITE" "$A"
export PYTHONPATH="$SITE:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 ANIMAMIMIC_WARP_CACHE=/root/warpcache
[ -d ".whl$step" ] && cp .whl$step/* "$W"/
[ -d .assets ] && cp .assets/* "$A"/
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
case $step in
A) python -m pip install -q --no-index --no-deps --no-compile --target "$SITE" "$W"/*.whl &&
   python -c "import trimesh, robust_laplacian, fast_simplification, igl; print('wheels ok')" ;;
B) cat "$W"/warpxz.part* | xz -d | tar xf - -C "$SITE" && rm -f "$W"/warpxz.part* &&
   python -c "import warp; warp.init()" &&
   python benchmarks/physics.py --device cuda --sizes "${SIZES:-1000,10000,50000,200000}" --cg-modes "${CG_MODES:-graph}" --out "$OUT/physics_cuda.json" ;;
bench) name=$1; shift; B=/root/bench_$name; mkdir -p $B
   timeout "${BENCH_TIMEOUT:-540}" python -m animamimic_addon.bench --assets "$A" --out $B --device cuda "$@"; rc=$?
   cp $B/results.json "$OUT/results_$name.json"; cp $B/results.md "$OUT/results_$name.md"; exit $rc ;;
esac
