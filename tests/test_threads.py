"""CPU thread choice from cores and load (animamimic_addon/threads.py)."""
import pytest
import torch

from animamimic_addon import threads
from animamimic_addon.errors import InputError


def test_choose_threads_leaves_loaded_cores_alone():
    assert threads.choose_threads(0, 2, 0.1) == 2  # idle: all cores
    assert threads.choose_threads(0, 2, 2.0) == 1  # two busy processes on two cores: one thread, not two
    assert threads.choose_threads(0, 2, 7.5) == 1  # never below one
    assert threads.choose_threads(0, 16, 4.2) == 12
    assert threads.choose_threads(0, 2, 2.0, own=2.0) == 2  # our own busy threads are not "others"
    assert threads.choose_threads(3, 2, 9.0) == 3  # an explicit setting wins
    with pytest.raises(InputError):
        threads.choose_threads(-1, 2, 0.0)


def test_prepare_env_sets_only_unset_variables(monkeypatch):
    monkeypatch.setattr(threads, "load_average", lambda: 0.0)
    monkeypatch.setattr(threads, "usable_cores", lambda: 4)
    env = {"OMP_NUM_THREADS": "3"}
    done = threads.prepare_env(0, env)
    assert env["OMP_WAIT_POLICY"] == "PASSIVE" and env["OMP_NUM_THREADS"] == "3"
    assert env["OPENBLAS_NUM_THREADS"] == "4" and "OMP_NUM_THREADS" not in done


def test_apply_sets_torch_threads(monkeypatch):
    n0 = torch.get_num_threads()
    try:
        monkeypatch.setattr(threads, "load_average", lambda: 5.0)
        monkeypatch.setattr(threads, "own_load", lambda: 0.0)
        monkeypatch.setattr(threads, "usable_cores", lambda: 2)
        info = threads.apply(0)
        assert info["threads"] == 1 and torch.get_num_threads() == 1 and threads.CHOSEN["threads"] == 1
        monkeypatch.setattr(threads, "load_average", lambda: 0.0)
        assert threads.apply(0)["threads"] == 2 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(n0)


def test_reuse_freed_memory_sets_glibc_malloc_unless_the_user_did(monkeypatch):
    import ctypes.util

    glibc = (ctypes.util.find_library("c") or "").startswith("libc.so")
    assert threads.reuse_freed_memory() is glibc  # this Linux machine: set
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "131072")
    assert threads.reuse_freed_memory() is False  # the user's own glibc tunable wins
