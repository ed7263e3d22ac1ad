#!/usr/bin/env bash
# Run the benchmarks on the GPU machine (Python 3.12 + torch there; no bpy, no network).
# The 149 MB warp wheel travels split in three ignored folders (.whl1-3, 50 MB parts) and the
# other wheels beside them, one folder per consecutive call while the machine stays warm:
#   step 1: render benchmark      (carry .whl1)      step 2: stage-1 benchmark (carry .whl2)
#   step 3: install wheels + physics benchmark (carry .whl3)
#   step 4: opencv + the ground-truth benchmark harness (carry .whl4 .assets)
set -uo pipefail
step=$1
W=/root/amwheels; SITE=/root/amsite
mkdir -p "$W" "$SITE"
export PYTHONPATH="$SITE:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 ANIMAMIMIC_WARP_CACHE=/root/warpcache
[ -d ".whl$step" ] && cp .whl$step/* "$W"/
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
case $step in
1) python benchmarks/render.py --device cuda --out "$OUT/render_cuda.json" ;;
2) python benchmarks/stage1.py --device cuda --asset demo/horse.glb --out "$OUT/stage1_cuda.json" ;;
3) cat "$W"/warp.part* > "$W/warp_lang-1.19.0-py3-none-manylinux_2_28_x86_64.whl" && rm -f "$W"/warp.part* &&
   python -m pip install -q --no-index --no-deps --no-compile --target "$SITE" "$W"/*.whl &&
   python -c "import warp; warp.init()" &&
   python benchmarks/physics.py --device cuda --out "$OUT/physics_cuda.json" ;;
4) python -m pip install -q --no-index --no-deps --no-compile --target "$SITE" "$W"/opencv*.whl &&
   python -m animamimic_addon.bench --assets .assets --out "$OUT/bench" --device cuda --frames 49 --res 256 \
     --variants rest full stage1 ;;
esac
