"""File I/O without Blender.

* :mod:`.gltf` -- glTF 2.0 reader: ``load_asset`` (bind-pose Mesh, Rig, clips), ``sample_clip``
  (records.Motion), ``sample_vertices`` / ``sample_morph_weights``, ``clip_motion_amount``.
* :mod:`.meshfile` -- ``load_mesh`` for glTF/OBJ/PLY/STL/OFF.
* :mod:`.frames` -- ``load_frames`` (image folder or video), ``resample_frames``, ``save_frames``.
* :mod:`.atomic` -- atomic file/JSON/folder writes.
* :mod:`.blender_math` -- pure frame conversions used by the Blender bridge (ops/bridge.py).

Submodules are imported on use (``from animamimic_addon.io import gltf``) so that importing the
package stays cheap.
"""
