"""recognizer.files.atomic_write: the whole content or the old file, the usual permissions, no leftovers."""

import os
import stat

import pytest

from recognizer import files


def test_atomic_write_writes_all_of_it_with_the_usual_permissions(tmp_path):
    target = tmp_path / "a" / "b" / "part.bin"
    data = os.urandom(3 * 1024 * 1024 + 17)          # more than one os.write may take at once
    assert files.atomic_write(target, data) == target
    assert target.read_bytes() == data
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~files._UMASK
    files.atomic_write(target, b"second")             # replaces
    assert target.read_bytes() == b"second"
    assert [p.name for p in target.parent.iterdir()] == ["part.bin"]


def test_a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "part.bin"
    target.write_bytes(b"old")

    def broken(fd):
        raise OSError(5, "I/O error")

    monkeypatch.setattr(os, "fsync", broken)
    with pytest.raises(OSError, match="I/O error"):
        files.atomic_write(target, b"new content")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["part.bin"]


def test_only_a_datasets_final_files_are_fsynced(tmp_path, monkeypatch):
    # parts and their sidecars skip fsync (every read checks them, a damaged one is made again);
    # frames.parquet and manifest.json are made durable
    from harsim.datasets import dataset
    from synthetic import ACTIVITIES, make_sequence

    synced = []
    real = os.fsync

    def counting(fd):
        synced.append(fd)
        real(fd)

    monkeypatch.setattr(os, "fsync", counting)
    files.atomic_write(tmp_path / "plain.bin", b"x", durable=False)
    assert synced == [] and (tmp_path / "plain.bin").read_bytes() == b"x"
    seq = make_sequence(next(iter(ACTIVITIES)), "p1", seed=0)
    seq.meta.update(id="s0", seed=1)
    dataset.write_part(seq, tmp_path / "ds")
    assert synced == []
    dataset.finalize(tmp_path / "ds", ["s0"], {"name": "t"})
    assert len(synced) == 2
    assert dataset.verify_part(dataset.part_path(tmp_path / "ds", "s0"))["id"] == "s0"
