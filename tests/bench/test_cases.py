"""The diagnosis scripts' shared choice of cases (animamimic_addon/bench/cases.py)."""
import argparse

from animamimic_addon.bench.cases import add_case_arguments, case_assets, case_config, case_setup


def test_quick_caps_frames_and_resolution_and_only_picks_assets(tmp_path):
    for name in ("b_fox.glb", "a_horse.gltf", "notes.txt"):
        (tmp_path / name).write_text("")
    p = argparse.ArgumentParser()
    add_case_arguments(p)
    args = p.parse_args(["--assets", str(tmp_path), "--quick", "--res", "512", "--set", "stage1.iterations=7"])
    cfg = case_config(args)
    assert (args.frames, args.res, cfg.render.resolution, cfg.stage1.iterations) == (24, 160, 160, 7)
    assert [a.name for a in case_assets(args)] == ["a_horse.gltf", "b_fox.glb"]
    args = p.parse_args(["--assets", str(tmp_path), "--only", "b_fox", "--res", "200"])
    assert case_config(args).render.resolution == 200 and args.frames == 49
    assert [a.name for a in case_assets(args)] == ["b_fox.glb"]
    args = p.parse_args(["--assets", str(tmp_path), "--quick", "--set", "device=cpu"])
    cfg, device, assets = case_setup(args)
    assert device == "cpu" and cfg.render.resolution == 160 and len(assets) == 2
    assert (args.loop, args.truth, args.debug, args.frame_res) == (False, "lbs", False, None)
