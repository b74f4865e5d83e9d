import pytest

from tacpat.atomic import atomic_output, atomic_save_npz, atomic_write_text


def test_failed_write_keeps_the_previous_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "catalog.parquet"
    atomic_write_text(target, "old")
    with pytest.raises(RuntimeError), atomic_output(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("writer crashed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["catalog.parquet"]


def test_npz_lands_whole(tmp_path):
    import numpy as np

    p = atomic_save_npz(tmp_path / "sub" / "a.npz", x=np.arange(3))
    assert np.array_equal(np.load(p)["x"], np.arange(3))
    assert sorted(q.name for q in p.parent.iterdir()) == ["a.npz"]
