"""save_atomic on a filesystem that really fills: a small tmpfs (mounting needs root; skipped otherwise)."""

from __future__ import annotations

import errno
import os
import subprocess
from contextlib import contextmanager

import pytest
import torch

from worker.training import save_atomic


@contextmanager
def small_fs(folder, size: str):
    """A tmpfs of `size` mounted on folder: ENOSPC for real once it is full."""
    folder.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.decode().strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def fill(folder) -> os.PathLike:
    """Write a filler file until the filesystem refuses (ENOSPC)."""
    filler = folder / "filler"
    with open(filler, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError as e:
            assert e.errno == errno.ENOSPC
    return filler


def test_a_full_disk_keeps_the_previous_checkpoint_whole(tmp_path):
    with small_fs(tmp_path / "fs", "4m") as fs:
        path = fs / "model" / "ckpt.pt"
        old = {"step": 10, "w": torch.arange(1000, dtype=torch.float32)}
        save_atomic(path, old)
        filler = fill(fs)
        new = {"step": 20, "w": torch.zeros(200_000)}  # 800 kB: more than is left
        with pytest.raises(OSError) as e:
            save_atomic(path, new)
        assert e.value.errno == errno.ENOSPC
        assert not path.with_suffix(".tmp").exists()  # the torn temporary file is gone, not taking space
        back = torch.load(path, weights_only=False)
        assert back["step"] == 10 and torch.equal(back["w"], old["w"])
        filler.unlink()  # space is back: the next save goes through
        save_atomic(path, new)
        assert torch.load(path, weights_only=False)["step"] == 20
