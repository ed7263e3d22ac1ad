import pytest


@pytest.fixture(scope="session")
def fox_gt(assets_dir):
    from animamimic_addon.perceive import evaluate as E

    return E.render_clip(str(assets_dir / "khronos_Fox.glb"), n_frames=20, res=144, clip="Run")
