"""AnimaMimic compute engine: plain Python (numpy, torch, warp), no bpy.

Layout follows the pipeline: io -> rig -> render -> perceive -> fit (stage 1) ->
physics (stage 2) -> bench.  Records live in :mod:`animamimic_addon.records`,
the configuration tree in :mod:`animamimic_addon.config`.
"""
__version__ = "0.1.0"
