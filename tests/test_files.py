"""idf.files.save_npz: whole files or none."""

from __future__ import annotations

import numpy as np
import pytest

from idf.files import save_npz


class _Broken:
    def __array__(self, *args, **kwargs):
        raise OSError("disk gone")


def test_save_npz_replaces_whole_files_and_leaves_nothing_on_failure(tmp_path):
    """It creates the folder, writes and replaces the file; a write that fails midway raises,
    keeps the previous file as it was and leaves no temporary file beside it."""
    path = tmp_path / "deep" / "x.npz"
    assert save_npz(path, a=np.arange(3)) == path
    save_npz(path, a=np.arange(5), b=np.ones(2))
    with np.load(path) as f:
        np.testing.assert_array_equal(f["a"], np.arange(5))
        np.testing.assert_array_equal(f["b"], np.ones(2))
    with pytest.raises(OSError, match="disk gone"):
        save_npz(path, a=np.zeros(4), b=_Broken())
    with np.load(path) as f:
        np.testing.assert_array_equal(f["a"], np.arange(5))
    assert sorted(p.name for p in path.parent.iterdir()) == ["x.npz"]
