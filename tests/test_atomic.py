import os
import stat
from pathlib import Path

import pytest

from sdlmvs_colmap.atomic import atomic_path, linked_tree, write_json, write_text


def test_atomic_write_leaves_no_temp_and_normal_permissions(tmp_path):
    target = tmp_path / "sub" / "a.json"
    write_json(target, {"x": 1})
    assert target.read_text().strip().startswith("{")
    assert [p.name for p in target.parent.iterdir()] == ["a.json"]
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask


def test_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_sweep_removes_only_atomic_temporaries(tmp_path):
    """A SIGKILL inside atomic_path leaves its temporary; the sweep removes exactly those."""
    import tempfile

    from sdlmvs_colmap.atomic import sweep_temporaries

    keep = [tmp_path / n for n in ("a.photometric.bin", ".hidden", "x.tmp.bin", ".a.b.tmp", "IMG.JPG")]
    for f in keep:
        f.write_bytes(b"1")
    # the names atomic_path gives (prefix ".<stem>.", suffix ".tmp<suffix>"), as a kill leaves them
    left = []
    for target in ("IMG_2.JPG.photometric.bin", "dsm.tif", "georef.json"):
        t = tmp_path / target
        fd, name = tempfile.mkstemp(prefix=f".{t.stem}.", suffix=f".tmp{t.suffix}", dir=tmp_path)
        os.close(fd)
        left.append(Path(name))
    assert sweep_temporaries(tmp_path) == 3
    assert all(f.exists() for f in keep) and not any(f.exists() for f in left)
    assert sweep_temporaries(tmp_path / "missing") == 0


def test_linked_tree_shares_files_until_one_is_replaced(tmp_path):
    src = tmp_path / "src"
    (src / "sub").mkdir(parents=True)
    (src / "sub" / "a.bin").write_text("old")
    (src / "link").symlink_to("sub")
    (tmp_path / "dst" / "stale").mkdir(parents=True)
    linked_tree(src, tmp_path / "dst")
    dst = tmp_path / "dst"
    assert not (dst / "stale").exists() and (dst / "link").is_symlink()
    assert os.path.samefile(src / "sub" / "a.bin", dst / "sub" / "a.bin")
    write_text(src / "sub" / "a.bin", "new")  # an atomic replace: the copy keeps the old file
    assert (dst / "sub" / "a.bin").read_text() == "old"
