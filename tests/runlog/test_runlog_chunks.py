"""The run log's chunk compression (runlog.writer._ChunkCompressor): what mcap's writer
calls as ``zstandard.compress`` is a zstd compressor made once per thread."""

from __future__ import annotations

import threading

import mcap.writer
import zstandard

import runlog  # noqa: F401  (installs the compressor)
from runlog.mcapfile import _ChunkCompressor


def test_mcap_compresses_chunks_with_a_compressor_per_thread():
    shim = mcap.writer.zstandard
    assert isinstance(shim, _ChunkCompressor)
    assert shim.ZstdDecompressor is zstandard.ZstdDecompressor  # the rest passes through
    chunks = [bytes(f'{{"t":{i * 0.01:.2f},"p":[{i},{2 * i},{3 * i}]}}', "ascii") * 4000
              for i in range(8)]  # fmt: skip
    out: dict[int, list[bytes]] = {}

    def compress(k: int) -> None:  # two threads at once: each has its own context
        out[k] = [shim.compress(c) for c in chunks for _ in range(5)]

    threads = [threading.Thread(target=compress, args=(k,)) for k in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for k in range(2):
        got = [zstandard.ZstdDecompressor().decompress(d) for d in out[k]]
        assert got == [c for c in chunks for _ in range(5)]
        assert all(len(d) < len(c) / 5 for d, c in zip(out[k][::5], chunks, strict=True))
