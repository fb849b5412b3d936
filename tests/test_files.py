"""The atomic writer: the new file appears whole, a failed write leaves the old one and no litter."""

import os

import pytest

from study import files


def test_write_replace_and_copy(tmp_path):
    p = files.write_text(tmp_path / "sub" / "a.txt", "one")
    assert p.read_text() == "one"
    files.write_text(p, "two")
    assert p.read_text() == "two"
    with files.atomic(tmp_path / "b.bin") as f:
        f.write(b"\x00\x01")
    files.copy(tmp_path / "b.bin", tmp_path / "c.bin")
    assert (tmp_path / "c.bin").read_bytes() == b"\x00\x01"
    assert sorted(os.listdir(tmp_path)) == ["b.bin", "c.bin", "sub"] and os.listdir(tmp_path / "sub") == ["a.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(p).st_mode & 0o777 == 0o666 & ~umask  # like open(): the umask decides, not 0600


def test_failed_write_keeps_the_old_file(tmp_path):
    p = files.write_text(tmp_path / "a.txt", "old")
    with pytest.raises(RuntimeError, match="boom"):
        with files.atomic(p, "w") as f:
            f.write("half")
            raise RuntimeError("boom")
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["a.txt"]
    with pytest.raises(ValueError, match="valid: wb, w"):
        with files.atomic(p, "a"):
            pass
