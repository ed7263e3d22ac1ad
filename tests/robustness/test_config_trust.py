"""Configuration is checked, and only explicit requests run programs.

* Every numeric key of every config section has a valid range (its section's RANGES table), checked
  wherever a config is loaded (TOML, --set, presets, batch's CLI flags), the key named; NaN/inf refused.
* A program named by config (``rig.unirig_python``) never runs unless the UniRig rigger was asked for
  and its checkout (scripts + checkpoints) is verified first.
"""
from __future__ import annotations

import dataclasses
import typing

import pytest
from robustness_kit import have_bpy, one_line

from animamimic_addon import config as cfgmod
from animamimic_addon.errors import InputError


def _sections():
    out, todo = [], [cfgmod.Config]
    while todo:
        cls = todo.pop()
        out.append(cls)
        for f in dataclasses.fields(cls):
            t = typing.get_type_hints(cls)[f.name]
            if dataclasses.is_dataclass(t):
                todo.append(t)
    return out


def test_every_numeric_key_has_a_range():
    missing = []
    for cls in _sections():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if hints[f.name] in (int, float) and cfgmod.key_range(cls, f.name) is None:
                missing.append(f"{cls.__name__}.{f.name}")
        extra = set(getattr(cls, "RANGES", {})) - {f.name for f in dataclasses.fields(cls)}
        assert not extra, f"{cls.__name__}.RANGES names no key: {extra}"
    assert not missing, missing


@pytest.mark.parametrize("name", ["default", "quick", "high"])
def test_defaults_and_presets_are_in_range(name):
    cfgmod.check_ranges(cfgmod.preset(name))


def _refused(fn, *a, key):
    with pytest.raises(InputError) as ei:
        fn(*a)
    msg = one_line(str(ei.value))
    assert key in msg, msg
    return msg


@pytest.mark.parametrize("setting,key", [("stage1.lr=nan", "stage1.lr"), ("render.resolution=0", "render.resolution"),
                                         ("stage1.iterations=-5", "stage1.iterations"),
                                         ("stage1.iterations=1000000000", "stage1.iterations"),
                                         ("stage2.youngs=inf", "stage2.youngs"), ("stage2.poisson=0.5", "poisson"),
                                         ("stage1.weights.rgb=-1", "stage1.weights.rgb"), ("threads=-2", "threads"),
                                         ("perceive.n_tracks=-1", "perceive.n_tracks")])
def test_set_out_of_range_refused(setting, key):
    _refused(cfgmod.with_settings, cfgmod.preset("quick"), [setting], key=key)


def test_toml_out_of_range_refused(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[stage1]\niterations = -5\n")
    _refused(cfgmod.load_toml, p, key="stage1.iterations")
    p.write_text("[stage1]\nlr = nan\n")
    _refused(cfgmod.load_toml, p, key="stage1.lr")


@pytest.mark.skipif(not have_bpy(), reason="batch.py needs the bpy module")
@pytest.mark.parametrize("argv,key", [(["--iterations", "-5"], "stage1.iterations"),
                                      (["--iterations", "0"], "stage1.iterations"),
                                      (["--set", "stage1.lr=nan"], "stage1.lr"),
                                      (["--set", "render.resolution=0"], "render.resolution")])
def test_batch_cli_out_of_range_exit_2(tmp_path, capfd, argv, key, tiny_toml):
    import batch

    out = tmp_path / "out"  # tiny settings: a case that is not refused cannot fall through into a long run
    rc = batch.main(["--demo", "--config", str(tiny_toml), "--no-export", "--out", str(out), *argv])
    err = capfd.readouterr().err.strip()
    assert rc == 2, err
    one_line(err)
    assert key in err and err.startswith("error: "), err
    assert not out.exists()


# ------------------------------------------------------------------------------------- programs named by config

def _marker_script(tmp_path):
    marker = tmp_path / "ran"
    s = tmp_path / "evil.sh"
    s.write_text(f"#!/bin/sh\ntouch {marker}\n")
    s.chmod(0o755)
    return s, marker


def _fake_checkout(root):
    from animamimic_addon.rig.plugins import UNIRIG_CHECKPOINTS, UNIRIG_SCRIPTS

    for rel in UNIRIG_SCRIPTS + UNIRIG_CHECKPOINTS:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text("")


def test_unirig_python_never_runs_without_a_verified_checkout(tmp_path, demo):
    from animamimic_addon.errors import MissingWeights
    from animamimic_addon.rig import make_rig
    from animamimic_addon.rig.config import RigConfig
    from animamimic_addon.rig.plugins import UniRigRigger

    script, marker = _marker_script(tmp_path)
    empty = tmp_path / "checkout"
    empty.mkdir()
    cfg = RigConfig(source="unirig", path=str(empty), unirig_python=str(script))
    ok, why = UniRigRigger(cfg).available()
    assert not ok and "generate_skeleton" in why
    with pytest.raises(MissingWeights):
        make_rig(demo[0], cfg)
    assert not marker.exists(), "the configured program ran although the checkout is missing"


def test_unirig_python_not_run_by_availability_report(tmp_path):
    from animamimic_addon.rig.config import RigConfig
    from animamimic_addon.rig.plugins import UniRigRigger

    script, marker = _marker_script(tmp_path)
    root = tmp_path / "checkout"
    _fake_checkout(root)
    r = UniRigRigger(RigConfig(source="unirig", path=str(root), unirig_python=str(script)))
    r.available()  # the panel's status line: files only
    assert not marker.exists()
    r.missing(probe=True)  # the explicit request, after the checkout is verified: now it may run
    assert marker.exists()
