"""io.atomic: writes appear whole or not at all; failures leave no temp files behind."""
import json
import os

import numpy as np
import pytest

from animamimic_addon.io import atomic


def test_write_bytes_text_json(tmp_path):
    p = tmp_path / "sub" / "a.bin"
    atomic.atomic_write_bytes(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    atomic.atomic_write_text(tmp_path / "t.txt", "héllo\n")
    assert (tmp_path / "t.txt").read_text(encoding="utf-8") == "héllo\n"
    atomic.atomic_write_json(tmp_path / "j.json", {"a": np.float32(1.5), "b": np.arange(3), "c": (1, 2)})
    assert json.loads((tmp_path / "j.json").read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": [1, 2]}
    assert sorted(os.listdir(tmp_path)) == ["j.json", "sub", "t.txt"]


def test_json_failure_keeps_old_file(tmp_path):
    p = tmp_path / "j.json"
    atomic.atomic_write_json(p, {"ok": 1})
    with pytest.raises(ValueError):
        atomic.atomic_write_json(p, {"bad": float("nan")})
    with pytest.raises(TypeError):
        atomic.atomic_write_json(p, {"bad": object()})
    assert json.loads(p.read_text()) == {"ok": 1}
    assert os.listdir(tmp_path) == ["j.json"]


def test_atomic_path_failure_leaves_nothing(tmp_path):
    p = tmp_path / "out.dat"
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(p) as tmp:
            with open(tmp, "wb") as fh:
                fh.write(b"partial")
            raise RuntimeError("boom")
    assert os.listdir(tmp_path) == []
    p.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_path(p) as tmp:
            open(tmp, "wb").write(b"new")
            raise KeyboardInterrupt
    assert p.read_bytes() == b"old" and os.listdir(tmp_path) == ["out.dat"]
    with atomic.atomic_path(p) as tmp:
        assert os.path.dirname(tmp) == str(tmp_path)  # same folder -> atomic rename
        open(tmp, "wb").write(b"new")
    assert p.read_bytes() == b"new" and os.listdir(tmp_path) == ["out.dat"]
    with pytest.raises(FileNotFoundError):
        with atomic.atomic_path(tmp_path / "never.dat"):
            pass  # nothing written -> error, no empty file
    assert os.listdir(tmp_path) == ["out.dat"]


def test_atomic_dir(tmp_path):
    out = tmp_path / "result"
    with atomic.atomic_dir(out) as d:
        open(os.path.join(d, "a.txt"), "w").write("1")
        assert not out.exists()
    assert (out / "a.txt").read_text() == "1"
    with pytest.raises(RuntimeError):
        with atomic.atomic_dir(out) as d:
            open(os.path.join(d, "b.txt"), "w").write("2")
            raise RuntimeError("boom")
    assert sorted(os.listdir(out)) == ["a.txt"] and os.listdir(tmp_path) == ["result"]
    with atomic.atomic_dir(out) as d:  # replaces the old folder as a whole
        open(os.path.join(d, "c.txt"), "w").write("3")
    assert sorted(os.listdir(out)) == ["c.txt"] and os.listdir(tmp_path) == ["result"]
    with pytest.raises(FileExistsError):
        with atomic.atomic_dir(out, overwrite=False):
            pass
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError):
        with atomic.atomic_dir(tmp_path / "file") as d:
            pass
    assert (tmp_path / "file").read_text() == "x"
    assert sorted(os.listdir(tmp_path)) == ["file", "result"]


def test_jsonable_makes_plain_json():
    import json

    import numpy as np

    from animamimic_addon.io.atomic import jsonable

    obj = {1: (np.float32(0.5), np.int64(3), np.bool_(True)), "a": np.arange(3), "nan": float("nan"), "p": object}
    out = jsonable(obj)
    assert out["1"] == [0.5, 3, True] and out["a"] == [0, 1, 2] and out["p"] == str(object)
    assert out["nan"] != out["nan"]  # kept as NaN unless asked
    strict = jsonable({"x": [np.float64("inf"), 1.0]}, finite=True)
    assert strict == {"x": [None, 1.0]}
    json.dumps(strict, allow_nan=False)
