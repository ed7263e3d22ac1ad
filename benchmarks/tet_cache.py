"""Fill the content-hashed tet cache (physics/tets.py) for the given glTF assets at the stage-2 defaults.

    ANIMAMIMIC_TET_CACHE=DIR python benchmarks/tet_cache.py ../shared/assets/*.glb

For machines without pytetwild's dependencies (pyvista, vtk), e.g. the GPU machine of benchmarks/gpu_steps.sh:
stage 2 there reads the tets this machine made, keyed by their content and pytetwild's version.
"""
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from animamimic_addon.config import Config  # noqa: E402
from animamimic_addon.io import gltf  # noqa: E402
from animamimic_addon.physics import tets  # noqa: E402


def main(paths):
    cfg = Config().stage2
    print("cache:", tets.tet_cache_dir())
    for p in paths:
        t = time.time()
        m = gltf.load_asset(p).mesh
        tv, tt = tets.tetrahedralize(m, cfg.edge_length_fac, max_faces=cfg.max_faces, envelope=cfg.envelope)
        print(Path(p).stem, len(tv), "verts", len(tt), "tets", round(time.time() - t, 1), "s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
