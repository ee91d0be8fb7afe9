"""LZF (liblzf) decompression and compression, as used by PCD ``DATA binary_compressed``.

Pure Python; no dependency. An LZF stream is a sequence of tokens, each
starting with a control byte ``c``:

* ``c < 32``: a literal run; the next ``c + 1`` bytes are copied to the output.
* ``c >= 32``: a back reference. ``L = c >> 5`` (1..7); if ``L == 7`` one more
  byte is added to it. The next byte ``b`` gives the distance
  ``d = ((c & 31) << 8 | b) + 1`` (1..8192); ``L + 2`` bytes are copied from
  ``d`` bytes back in the output (the copy may overlap what it writes, which
  repeats the last ``d`` bytes).
"""

from __future__ import annotations

__all__ = ["lzf_compress", "lzf_decompress"]

_MAX_LITERAL = 32
_MAX_OFFSET = 8192
_MAX_REF = 7 + 255 + 2


def lzf_decompress(data: bytes | bytearray | memoryview, expected_size: int) -> bytes:
    """Decompress an LZF stream that must expand to exactly ``expected_size`` bytes.

    Raises:
        ValueError: the stream is corrupt (ends inside a token, refers to data
            before the start of the output) or expands to another size.
    """
    src = bytes(data)
    n = len(src)
    out = bytearray()
    ip = 0
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:
            end = ip + ctrl + 1
            if end > n:
                raise ValueError(f"LZF stream ends inside a literal run at byte {ip - 1}")
            out += src[ip:end]
            ip = end
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= n:
                raise ValueError(f"LZF stream ends inside a back reference at byte {ip - 1}")
            length += src[ip]
            ip += 1
        if ip >= n:
            raise ValueError(f"LZF stream ends inside a back reference at byte {ip - 1}")
        dist = ((ctrl & 31) << 8 | src[ip]) + 1
        ip += 1
        length += 2
        start = len(out) - dist
        if start < 0:
            raise ValueError(f"LZF back reference at byte {ip - 2} points {-start} bytes before the start")
        if dist >= length:
            out += out[start : start + length]
        else:  # overlapping copy: the last `dist` bytes repeat
            pattern = out[start:]
            out += (pattern * (length // dist + 1))[:length]
        if len(out) > expected_size:
            break
    if len(out) != expected_size:
        raise ValueError(f"LZF stream expands to {len(out)}{'+' if ip < n else ''} bytes, expected {expected_size}")
    return bytes(out)


def lzf_compress(data: bytes | bytearray | memoryview) -> bytes:
    """Compress ``data`` into an LZF stream that :func:`lzf_decompress` (and liblzf) read.

    A greedy matcher over 3-byte prefixes: not as tight as liblzf, and a Python
    loop (roughly 1 s per MB), meant for writing test and small user files.
    """
    src = bytes(data)
    n = len(src)
    out = bytearray()
    table: dict[bytes, int] = {}
    lit = 0  # start of the pending literal run
    i = 0
    while i + 2 < n:
        key = src[i : i + 3]
        ref = table.get(key)
        table[key] = i
        if ref is None or i - ref > _MAX_OFFSET:
            i += 1
            continue
        length = 3
        limit = min(_MAX_REF, n - i)
        while length < limit and src[ref + length] == src[i + length]:
            length += 1
        _emit_literals(out, src, lit, i)
        dist = i - ref - 1
        code = length - 2
        if code < 7:
            out.append(code << 5 | dist >> 8)
        else:
            out.append(7 << 5 | dist >> 8)
            out.append(code - 7)
        out.append(dist & 0xFF)
        i += length
        lit = i
    _emit_literals(out, src, lit, n)
    return bytes(out)


def _emit_literals(out: bytearray, src: bytes, start: int, stop: int) -> None:
    for a in range(start, stop, _MAX_LITERAL):
        b = min(a + _MAX_LITERAL, stop)
        out.append(b - a - 1)
        out += src[a:b]
