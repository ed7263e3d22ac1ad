"""The extension as Blender installs it: manifest validation and build with Blender's own tool,
install + enable headless, registration, preferences, the dependency installer (offline)."""
from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import addon_utils
import bpy
import pytest

ROOT = Path(__file__).resolve().parents[2]
EXT_CLI = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
MODULE = "bl_ext.user_default.animamimic"


def _cli(*args):
    if not EXT_CLI.is_file():
        pytest.skip(f"Blender's extension tool not found at {EXT_CLI}")
    return subprocess.run([sys.executable, str(EXT_CLI), *args], capture_output=True, text=True, timeout=120)


def test_manifest_validates():
    r = _cli("validate", str(ROOT))
    assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr


def _make_wheel(folder: Path, name="am_probe_pkg", version="0.1") -> Path:
    """A minimal pure-Python wheel built by hand (no network, no build backend)."""
    whl = folder / f"{name}-{version}-py3-none-any.whl"
    di = f"{name}-{version}.dist-info"
    files = {f"{name}/__init__.py": "VALUE = 42\n",
             f"{di}/METADATA": f"Metadata-Version: 2.1\nName: {name.replace('_', '-')}\nVersion: {version}\n",
             f"{di}/WHEEL": "Wheel-Version: 1.0\nGenerator: hand\nRoot-Is-Purelib: true\nTag: py3-none-any\n"}
    files[f"{di}/RECORD"] = "".join(f"{k},,\n" for k in files) + f"{di}/RECORD,,\n"
    with zipfile.ZipFile(whl, "w") as z:
        for k, v in files.items():
            z.writestr(k, v)
    return whl


@pytest.fixture()
def installed(tmp_path):
    """Build the zip with Blender's tool and install + enable it into the user_default repository."""
    alias = sys.modules.get("animamimic")  # the same classes registered through the test alias would clash
    if alias is not None:
        alias.unregister()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    zpath = tmp_path / "animamimic.zip"
    r = _cli("build", "--source-dir", str(ROOT), "--output-filepath", str(zpath))
    assert r.returncode == 0 and zpath.is_file(), r.stdout + r.stderr
    names = zipfile.ZipFile(zpath).namelist()
    assert "blender_manifest.toml" in names and "ops/bridge.py" in names and "requirements.txt" in names
    assert not any(n.startswith((".venv/", "node_modules/", "tests/", ".git/")) for n in names)
    res = bpy.ops.extensions.package_install_files(filepath=str(zpath), repo="user_default",
                                                   enable_on_install=True)
    assert res == {"FINISHED"}
    yield sys.modules[MODULE]
    if MODULE in bpy.context.preferences.addons:
        addon_utils.disable(MODULE, default_set=True)


def test_install_enable_register_disable(installed):
    mod = installed
    assert MODULE in bpy.context.preferences.addons
    prefs = bpy.context.preferences.addons[MODULE].preferences
    assert (prefs.device, prefs.threads, prefs.debug) == ("auto", 0, False)
    assert hasattr(bpy.types, "ANIMAMIMIC_OT_install_dependencies")
    registered = [c for _, done in mod.ops._registered for c in done]
    registered += [c for _, done in mod.panels._registered for c in done]
    assert registered and all(c.is_registered for c in registered)
    addon_utils.disable(MODULE, default_set=True)
    assert MODULE not in bpy.context.preferences.addons
    assert not hasattr(bpy.types, "ANIMAMIMIC_OT_install_dependencies")
    assert not any(c.is_registered for c in registered)
    for _ in range(2):  # enable/disable twice, and unregister twice, cleanly
        addon_utils.enable(MODULE, default_set=True)
        assert hasattr(bpy.types, "ANIMAMIMIC_OT_install_dependencies")
        addon_utils.disable(MODULE, default_set=True)
        mod = sys.modules[MODULE]
        mod.unregister()
        assert not hasattr(bpy.types, "ANIMAMIMIC_OT_install_dependencies")


def test_register_unregister_twice_as_plain_package(am):
    """The package loaded as `animamimic` (tests/batch) registers and unregisters idempotently."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    am.register()
    am.register()
    assert hasattr(bpy.types, "ANIMAMIMIC_OT_install_dependencies")
    am.unregister()
    am.unregister()
    assert not hasattr(bpy.types, "ANIMAMIMIC_OT_install_dependencies")
    assert am.ops._registered == [] and am.panels._registered == []


def test_requirements_for_blender(am):
    req = am.requirement_lines()
    names = [r.split("=")[0].split("<")[0].split(">")[0].lower() for r in req]
    assert "torch" in names and "warp-lang" in names
    assert not {"bpy", "numpy", "pytest"} & set(names)


def test_dependency_install_button_and_folder_offline(installed, tmp_path, monkeypatch):
    """The preferences button runs pip with Blender's Python into the extension's own site-packages
    (here offline from a local wheel via pip's own environment variables), and a deps folder is put
    on sys.path; disabling the add-on takes both off sys.path again."""
    mod = installed
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    _make_wheel(wheels)
    monkeypatch.setenv("PIP_NO_INDEX", "1")
    monkeypatch.setenv("PIP_FIND_LINKS", str(wheels))
    monkeypatch.setattr(mod, "requirement_lines", lambda path=None: ["am-probe-pkg==0.1"])
    assert bpy.ops.animamimic.install_dependencies(timeout=300) == {"FINISHED"}, "\n".join(mod.INSTALLER.log)
    target = Path(mod.user_site_packages())
    assert (target / "am_probe_pkg" / "__init__.py").is_file()
    assert str(target) in sys.path
    import am_probe_pkg
    assert am_probe_pkg.VALUE == 42

    venv_site = tmp_path / "venv_site"
    (venv_site / "am_probe_other").mkdir(parents=True)
    (venv_site / "am_probe_other" / "__init__.py").write_text("VALUE = 7\n")
    prefs = bpy.context.preferences.addons[MODULE].preferences
    prefs.deps_dir = str(venv_site)
    assert str(venv_site) in sys.path
    import am_probe_other
    assert am_probe_other.VALUE == 7
    addon_utils.disable(MODULE, default_set=True)
    assert str(venv_site) not in sys.path and str(target) not in sys.path


def test_dependency_install_failure_is_reported(installed, tmp_path, monkeypatch):
    mod = installed
    monkeypatch.setenv("PIP_NO_INDEX", "1")
    monkeypatch.setenv("PIP_FIND_LINKS", str(tmp_path))
    monkeypatch.setattr(mod, "requirement_lines", lambda path=None: ["am-probe-missing==9.9"])
    with pytest.raises(RuntimeError, match="pip failed"):
        bpy.ops.animamimic.install_dependencies(timeout=300)
