#!/usr/bin/env bash
# The stage-1 anatomy priors (articulation, ground) on the GPU machine, as parallel harness jobs on one GPU.
# Two consecutive calls while the machine stays warm (the tree that travels is capped at 64 MiB):
#   install A: carry .whlA (opencv-contrib-python-headless cp312 wheel) and .assets (copy of the shared assets)
#   install C + run: carry .whlC (trimesh, libigl, robust-laplacian, fast-simplification), then the jobs below
# Each job: python -m animamimic_addon.bench --assets .assets --device cuda ARGS; all results.json go back as one
# tar.  Jobs run side by side (several processes share the GPU): stage-1 seconds compare within a job, not across.
set -uo pipefail
step=$1; shift
SITE=/root/amsite; A=/root/amassets
mkdir -p "$SITE" "$A"
export PYTHONPATH="$SITE:${PYTHONPATH:-}" PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
case $step in
A) cp .assets/* "$A"/ && python -m pip install -q --no-index --no-deps --no-compile --target "$SITE" .whlA/*.whl &&
   python -c "import cv2, numpy, scipy; print('A ok', cv2.__version__, numpy.__version__, scipy.__version__)" ;;
C) python -m pip install -q --no-index --no-deps --no-compile --target "$SITE" .whlC/*.whl &&
   python -c "import trimesh, igl, robust_laplacian, fast_simplification; print('C ok')" || exit 1
   L=${LIMIT:-500}; R=/root/res; mkdir -p $R
   job() { name=$1; shift; timeout "$L" python -m animamimic_addon.bench --assets "$A" --out $R/$name --device cuda "$@" \
           > $R/$name.log 2>&1; echo "$name rc=$?" >> $R/rc.txt; }
   H1="khronos_CesiumMan khronos_Fox"; H2="khronos_RiggedSimple quaternius_Horse"
   H3="quaternius_Snake quaternius_Trex"; H4="quaternius_Wasp threejs_RobotExpressive"
   for a in $H1 $H2 $H3 $H4; do job default_$a --only $a --variants plain no_ground stage1 & done
   i=0
   for h in "$H1" "$H2" "$H3" "$H4"; do i=$((i+1))
     job quick$i --quick --only $h --variants plain stage1 no_articulation no_ground &
   done
   job clips_a --quick --only $H1 $H2 --clip run jump attack --variants plain no_ground stage1 &
   job clips_b --quick --only $H3 $H4 --clip run jump attack --variants plain no_ground stage1 &
   job azimuth_a --quick --only $H1 $H2 --azimuth 30 90 --variants plain no_ground stage1 &
   job azimuth_b --quick --only $H3 $H4 --azimuth 30 90 --variants plain no_ground stage1 &
   wait
   (cd $R && tar czf "$OUT/results.tar.gz" */results.json */results.md *.log rc.txt) ;;
esac
