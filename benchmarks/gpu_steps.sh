#!/usr/bin/env bash
# Run the benchmarks on the GPU machine (Python 3.12 + torch there; no bpy, no network).
# The tree that travels is capped at 64 MiB, so the cp312 wheels travel in three ignored folders, one per
# consecutive call while the machine stays warm (each is installed under /root, outside the repo copy):
#   A: .whlA (opencv-contrib-python-headless, trimesh, fast-simplification, robust-laplacian)
#   C: .whlC (libigl + the first part of Warp: warp/ + dist-info without warp-clang.so, tar | xz -9, split) + .assets
#      (the glTF assets, ../shared/assets/*.glb; A or C copies them wherever they travel)
#   B: .whlB (the rest of Warp, and tets/: fTetWild meshes of the assets from this machine's content-hashed tet
#      cache with pytetwild's dist-info, because pytetwild needs pyvista + vtk, too large to carry: stage 2 reads
#      the cache, ANIMAMIMIC_TET_CACHE); unpacks Warp, then runs what follows "B" as a command (e.g. "perf")
#      Fill the cache with ANIMAMIMIC_TET_CACHE=.whlB/tets python benchmarks/tet_cache.py ../shared/assets/*.glb
# Build them on a machine with network:
#   pip download --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 --no-deps ...
#   unzip the warp-lang wheel, rm warp/bin/warp-clang.so (CPU code generation only), tar | xz -9 | split -b 40000000
# Steps after B (in the same or a later call):
#   perf: stage-1 scaling + CUDA kernel profile, then a default-settings stage 1 + stage 2 on Fox (timings alone)
#   bench NAME [ARGS]: the ground-truth harness on the copied assets, results_NAME.json/.md to $OUT
#   jobs [VARIANTS]: the default-settings benchmark of all 8 assets as parallel processes on one card (jobs per
#      hour; variants default "plain stage1", e.g. "no_flip stage1 stage1+2" after step B); JOBS_NAME and
#      JOBS_ARGS name and add harness options, e.g. JOBS_NAME=jump JOBS_ARGS="--clip jump"; JOBS_ONLY lists the
#      assets (stems) to run, one process each (default: all 8)
#   clips: the same with --clip run jump attack and --azimuth 30 90 (one process per asset and choice)
set -uo pipefail
step=$1; shift
SITE=/root/amsite; A=/root/amassets; R=/root/res
mkdir -p "$SITE" "$A" "$R"
export PYTHONPATH="$SITE:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 ANIMAMIMIC_WARP_CACHE=/root/warpcache OMP_NUM_THREADS=1
export ANIMAMIMIC_TET_CACHE=/root/tets
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import torch, numpy, scipy; print('torch', torch.__version__, 'numpy', numpy.__version__, 'scipy', scipy.__version__)"
job() { name=$1; shift; s=$(date +%s.%N)
        timeout "${LIMIT:-540}" python -m animamimic_addon.bench --assets "$A" --out $R/$name --device cuda "$@" \
          > $R/$name.log 2>&1; rc=$?
        echo "$name rc=$rc wall=$(python -c "print(round($(date +%s.%N)-$s,1))")" >> $R/rc.txt; }
case $step in
A) { [ ! -d .assets ] || cp .assets/* "$A"/; } && python -m pip install -q --no-index --no-deps --no-compile --target "$SITE" .whlA/*.whl &&
   python -c "import cv2, trimesh, robust_laplacian, fast_simplification; print('A ok', cv2.__version__)" ;;
C) { [ ! -d .assets ] || cp .assets/* "$A"/; } &&
   python -m pip install -q --no-index --no-deps --no-compile --target "$SITE" .whlC/*.whl &&
   cp .whlC/warpxz.part* /root/ && python -c "import igl; print('C ok')" ;;
B) cat /root/warpxz.part* .whlB/warpxz.part* | xz -d | tar xf - -C "$SITE" && rm -f /root/warpxz.part* &&
   mkdir -p /root/tets && cp .whlB/tets/* /root/tets/ && cp -r .whlB/pytetwild-*.dist-info "$SITE"/ &&
   python -c "import warp; warp.init(); print('warp ok', warp.get_cuda_device_count())" && [ $# -gt 0 ] && "$0" "$@" ;;
perf) python benchmarks/scaling.py --device cuda --profile --fit --grid 49:256:0,49:512:0,49:512:1,97:256:0,25:256:0,49:256:2 \
        --out "$OUT/scaling_cuda.json" 2>&1 | tail -20
   job fox_default --only khronos_Fox --variants stage1+2; tail -5 $R/fox_default.log
   cp $R/fox_default/results.json "$OUT/results_fox_default.json"; cat $R/rc.txt ;;
bench) name=$1; shift; job "$name" "$@"; tail -5 $R/$name.log
   cp $R/$name/results.json "$OUT/results_$name.json"; cp $R/$name/results.md "$OUT/results_$name.md" ;;
jobs) s=$(date +%s); V=${*:-plain stage1}; N=${JOBS_NAME:-default}
   # shellcheck disable=SC2086  # JOBS_ARGS: more harness options, e.g. "--clip jump" (with JOBS_NAME=jump)
   for a in ${JOBS_ONLY:-$(cd "$A" && ls *.glb | sed 's/\.glb$//')}; do
     job ${N}_$a --only $a --variants $V ${JOBS_ARGS:-} & done
   wait; echo "$N: $(ls -d $R/${N}_*/ | wc -l) jobs wall $(( $(date +%s) - s )) s" >> $R/rc.txt; cat $R/rc.txt
   (cd $R && tar czf "$OUT/results_jobs_$N.tar.gz" ${N}_*/results.json ${N}_*.log rc.txt) ;;
clips) n=0
   for a in $(cd "$A" && ls *.glb | sed 's/\.glb$//'); do
     job clips_$a --only $a --clip run jump attack --variants plain stage1 &
     job az_$a --only $a --azimuth 30 90 --variants plain stage1 &
     n=$((n+2)); [ $n -ge "${CLIPS_PARALLEL:-8}" ] && { wait; n=0; }
   done; wait; cat $R/rc.txt
   (cd $R && tar czf "$OUT/results_clips.tar.gz" */results.json */results.md *.log rc.txt) ;;
esac
