"""The shared helpers of selfdeco_lite.utils."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from selfdeco_lite import utils


def test_file_digest_matches_hashlib(tmp_path):
    p = tmp_path / "f.bin"
    p.write_bytes(bytes(range(256)) * 5000)  # more than one chunk
    assert utils.sha256_file(p) == hashlib.sha256(p.read_bytes()).hexdigest()
    assert utils.file_digest(p, "md5", chunk_size=1000) == hashlib.md5(p.read_bytes()).hexdigest()


def test_image_to_tensor_values_and_errors():
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    x = utils.image_to_tensor(rgb)
    assert x.shape == (1, 3, 2, 3) and x.dtype == torch.float32
    assert float(x[0, 2, 1, 2]) == pytest.approx(rgb[1, 2, 2] / 255)
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        utils.image_to_tensor(rgb.astype(np.float32))


def test_markdown_tables():
    assert utils.markdown_table([{"a": 1}, {"b": 0.25}]) == "| a | b |\n|---|---|\n| 1 |  |\n|  | 0.250 |"
    assert utils.markdown_table([["x", 2.0]], digits=1, header=["k", "v"]) == "| k | v |\n|---|---|\n| x | 2.0 |"
    assert utils.markdown_header(["k", "v"]) + "\n" + utils.markdown_row(["x", 2.0], 1) == \
        utils.markdown_table([["x", 2.0]], digits=1, header=["k", "v"])
    with pytest.raises(ValueError, match="2 columns in the header but a row has 3"):
        utils.markdown_table([[1, 2, 3]], header=["a", "b"])
    with pytest.raises(ValueError, match="need a header"):
        utils.markdown_table([[1, 2]])


def test_one_progress_switch(monkeypatch):
    monkeypatch.delenv(utils.PROGRESS_ENV, raising=False)
    assert utils.progress_enabled() and utils.progress_enabled(True) and not utils.progress_enabled(False)
    monkeypatch.setenv(utils.PROGRESS_ENV, "0")  # the notebooks' process-wide off switch wins
    assert not utils.progress_enabled() and not utils.progress_enabled(True)
    assert list(utils.progress_bar(range(3), enabled=True)) == [0, 1, 2]
