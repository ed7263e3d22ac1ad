import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Stage-1 tests are small: one torch thread avoids OpenMP oversubscription on a busy CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def quadruped():
    """(mesh, rig, mirror axis, limb chains) of the synthetic quadruped (fit/synthetic.py), as stage 1 sees it."""
    from animamimic_addon.config import Config
    from animamimic_addon.fit import stage1 as S
    from animamimic_addon.fit import synthetic as syn
    from animamimic_addon.fit.flip import limb_chains

    mesh, rig = syn.quadruped_mesh_rig()
    s1 = Config().stage1
    axis, note = S.single_mirror_plane(mesh.vertices, s1, mesh.diagonal())
    assert axis is not None, note
    return mesh, rig, axis, limb_chains(S.articulation_of(rig, mesh, s1, axis), rig.parents)
