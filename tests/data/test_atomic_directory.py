"""atomic_directory: the recorders' "build beside, then rename" (root absent, old, or complete; never half)."""

import pytest

from lerobot_temporalflow.data.label_store import atomic_directory


def test_success_replaces_root_and_leaves_no_temp(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "old.txt").write_text("old")
    with atomic_directory(root, overwrite=True) as tmp:
        assert tmp.parent == tmp_path and not tmp.exists()
        tmp.mkdir()
        (tmp / "new.txt").write_text("new")
        assert (root / "old.txt").read_text() == "old"  # untouched until the block succeeds
    assert sorted(p.name for p in root.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_error_keeps_the_old_root_and_removes_the_temp(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "old.txt").write_text("old")
    with pytest.raises(RuntimeError, match="boom"), atomic_directory(root, overwrite=True) as tmp:
        tmp.mkdir()
        (tmp / "half.txt").write_text("half")
        raise RuntimeError("boom")
    assert sorted(p.name for p in root.iterdir()) == ["old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_existing_root_needs_overwrite(tmp_path):
    (tmp_path / "ds").mkdir()
    with pytest.raises(FileExistsError, match=r"ds exists; pass overwrite=True"):
        with atomic_directory(tmp_path / "ds"):
            pass
