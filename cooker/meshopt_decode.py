"""The meshopt buffer-view codecs of EXT_meshopt_compression and KHR_meshopt_compression.

Written from the two extensions' specifications (bitstream appendix A, filters appendix B); no
code was copied. Why our own decoder: the one PyPI binding of the reference library is an
unmaintained alpha sdist (a C++ build at install time) whose bundled library predates the KHR
extension's colour filter. The output is bit for bit that of the reference decoder (tests
compare every buffer view of the compressed corpus with the reference decodes).

Input/output (arrays in, arrays out, no hidden state):
    `decode_attributes`, `decode_triangles` and `decode_indices` take the compressed bytes and
    the declared `count` and `stride`, and return `count * stride` bytes (uint8); `unfilter`
    applies a filter to those bytes in place. A stream that is malformed, truncated, too long
    or that would read outside itself raises `MeshoptError` naming the reason; no read or
    write ever leaves the input or the output (every cursor is checked before it is used).

Invariants:
* The caller has checked `count * stride` against its limits: the output is the only
  allocation proportional to it, besides one 256-element block of scratch.
* The byte-stream loops are compiled by numba (`cache=True`), vectorized numpy does the
  filters. Compiled kernels report a status code (0 success, negative a reason in `_REASONS`)
  instead of raising, so a hostile stream costs at most one pass over its own bytes.
"""

from __future__ import annotations

import numpy as np

from runtime.jit import jit

MODES = ("ATTRIBUTES", "TRIANGLES", "INDICES")
FILTERS = ("NONE", "OCTAHEDRAL", "QUATERNION", "EXPONENTIAL", "COLOR")


class MeshoptError(ValueError):
    """A compressed stream that does not decode to its declared layout."""


_REASONS = {
    -1: "the stream ends before its data does (truncated)",
    -2: "bytes remain between the decoded data and the stream's tail (too long or corrupt)",
    -3: "unknown header byte (not a meshopt stream of this mode, or an unsupported version)",
    -4: "a channel mode in the tail block is not one the format defines",
    -5: "the triangle code table is malformed (its last two bytes must be 0, no 0xf nibble)",
    -6: "a triangle reads an edge or vertex that the stream never wrote",
    -7: "a variable-length integer runs over 5 bytes",
}


def _raise(status: int, what: str) -> None:
    if status < 0:
        raise MeshoptError(f"{what}: {_REASONS.get(status, f'status {status}')}")


# --- mode 0: attributes -------------------------------------------------------------------------

# Bits per delta of a group, by header bits: version 0, then version 1 control modes 0 and 1.
_GROUP_BITS = np.array([[0, 2, 4, 8], [0, 1, 2, 4], [1, 2, 4, 8]], dtype=np.int64)


@jit
def _unpack_group(src: np.ndarray, pos: int, end: int, bits: int, dst: np.ndarray,
                  dpos: int) -> int:
    """Decode the 16 byte deltas of one group at src[pos] into dst[dpos:dpos+16]; returns the
    position after the group or -1 when it would read past `end`."""
    if bits == 0:
        for i in range(16):
            dst[dpos + i] = 0
        return pos
    if bits == 8:
        if pos + 16 > end:
            return -1
        for i in range(16):
            dst[dpos + i] = src[pos + i]
        return pos + 16
    packed = 2 * bits  # 16 deltas of `bits` bits
    if pos + packed > end:
        return -1
    extra = pos + packed
    sentinel = (1 << bits) - 1
    per_byte = 8 // bits
    for i in range(16):
        byte = src[pos + i // per_byte]
        if bits == 1:
            v = (byte >> (i % 8)) & 1  # least significant bit first
        else:
            v = (byte >> (8 - bits - bits * (i % per_byte))) & sentinel  # most significant first
        if v == sentinel:
            if extra >= end:
                return -1
            v = src[extra]
            extra += 1
        dst[dpos + i] = v
    return extra


@jit
def _decode_block_bytes(src: np.ndarray, pos: int, end: int, n: int, stride: int,
                        version: int, buf: np.ndarray) -> int:
    """The `stride` byte planes of one block of `n` elements into buf[k * aligned + i]."""
    groups = (n + 15) // 16
    aligned = groups * 16
    control = pos
    if version == 1:
        pos += stride // 4
        if pos > end:
            return -1
    for k in range(stride):
        ctrl = 0
        if version == 1:
            ctrl = (src[control + k // 4] >> (2 * (k % 4))) & 3
        base = k * aligned
        if ctrl == 2:  # all deltas zero
            for i in range(aligned):
                buf[base + i] = 0
            continue
        if ctrl == 3:  # literal bytes, n of them, no header
            if pos + n > end:
                return -1
            for i in range(n):
                buf[base + i] = src[pos + i]
            pos += n
            continue
        table = ctrl + 1 if version == 1 else 0
        header = pos
        pos += (groups + 3) // 4
        if pos > end:
            return -1
        for g in range(groups):
            mode = (src[header + g // 4] >> (2 * (g % 4))) & 3
            pos = _unpack_group(src, pos, end, _GROUP_BITS[table, mode], buf, base + 16 * g)
            if pos < 0:
                return -1
    return pos


@jit
def _apply_deltas(buf: np.ndarray, n: int, stride: int, aligned: int, last: np.ndarray,
                  channels: np.ndarray, out: np.ndarray, out_pos: int) -> None:
    """Undo the byte, 16-bit or rotated-XOR deltas of one block, element by element."""
    for c in range(stride // 4):
        mode = channels[c] & 15
        for j in range(4 * c, 4 * c + 4, 2 if mode == 1 else (4 if mode == 2 else 1)):
            if mode == 0:
                p = np.int64(last[j])
                for i in range(n):
                    d = np.int64(buf[j * aligned + i])
                    p = (p + ((-(d & 1)) ^ (d >> 1))) & 0xFF
                    out[out_pos + i * stride + j] = p
                last[j] = p
            elif mode == 1:
                p = np.int64(last[j]) | (np.int64(last[j + 1]) << 8)
                for i in range(n):
                    d = np.int64(buf[j * aligned + i]) | (np.int64(buf[(j + 1) * aligned + i]) << 8)
                    p = (p + ((-(d & 1)) ^ (d >> 1))) & 0xFFFF
                    out[out_pos + i * stride + j] = p & 0xFF
                    out[out_pos + i * stride + j + 1] = p >> 8
                last[j] = p & 0xFF
                last[j + 1] = p >> 8
            else:
                r = np.int64(channels[c] >> 4)
                p = np.int64(0)
                for b in range(4):
                    p |= np.int64(last[j + b]) << (8 * b)
                for i in range(n):
                    d = np.int64(0)
                    for b in range(4):
                        d |= np.int64(buf[(j + b) * aligned + i]) << (8 * b)
                    d = ((d >> r) | (d << ((32 - r) & 31))) & 0xFFFFFFFF
                    p ^= d
                    for b in range(4):
                        out[out_pos + i * stride + j + b] = (p >> (8 * b)) & 0xFF
                for b in range(4):
                    last[j + b] = (p >> (8 * b)) & 0xFF


@jit
def _decode_attributes(src: np.ndarray, count: int, stride: int, out: np.ndarray) -> int:
    size = src.shape[0]
    if size < 1 or (src[0] & 0xF0) != 0xA0:
        return -3
    version = src[0] & 0x0F
    if version > 1:
        return -3
    tail = stride + (stride // 4 if version == 1 else 0)
    tail_padded = max(tail, 32 if version == 0 else 24)
    if size < 1 + tail_padded:
        return -1
    end = size - tail_padded
    last = src[size - tail:size - tail + stride].copy()
    channels = np.zeros(stride // 4, dtype=np.uint8)
    if version == 1:
        channels[:] = src[size - stride // 4:size]
        for c in range(stride // 4):
            mode = channels[c] & 15
            if mode > 2 or (mode < 2 and channels[c] >> 4 != 0):
                return -4
    max_block = min((8192 // stride) & ~15, 256)
    buf = np.empty(max_block * stride, dtype=np.uint8)
    pos = 1
    for start in range(0, count, max_block):
        n = min(max_block, count - start)
        pos = _decode_block_bytes(src, pos, end, n, stride, version, buf)
        if pos < 0:
            return -1
        _apply_deltas(buf, n, stride, ((n + 15) // 16) * 16, last, channels, out, start * stride)
    return 0 if pos == end else -2


def decode_attributes(data: bytes | memoryview | np.ndarray, count: int, stride: int
                      ) -> np.ndarray:
    """Mode ATTRIBUTES (versions 0 and 1): `count` elements of `stride` bytes, as uint8."""
    if stride % 4 or not 4 <= stride <= 256:
        raise MeshoptError(f"ATTRIBUTES byteStride {stride} is not a multiple of 4 in [4, 256]")
    src = np.frombuffer(data, dtype=np.uint8)
    out = np.empty(count * stride, dtype=np.uint8)
    _raise(_decode_attributes(src, count, stride, out), "ATTRIBUTES stream")
    return out


# --- mode 1: triangles --------------------------------------------------------------------------

@jit
def _varint(src: np.ndarray, pos: int, end: int) -> tuple[int, int]:
    """(value, next position) of an unsigned LEB128 of 1-5 bytes; position -1 when it runs out,
    -7 when longer than 5 bytes."""
    value = np.int64(0)
    for i in range(5):
        if pos >= end:
            return 0, -1
        b = np.int64(src[pos])
        pos += 1
        value |= (b & 0x7F) << (7 * i)
        if b < 0x80:
            return value & 0xFFFFFFFF, pos
    return 0, -7


# Decoder state of mode TRIANGLES, one int64 array: FIFO write offsets, entries written (at most
# 16; reading past them is invalid), next new vertex, last explicit index, read position.
_E_OFF, _V_OFF, _E_N, _V_N, _NEXT, _LAST, _POS = range(7)


@jit
def _push_vertex(st: np.ndarray, verts: np.ndarray, v: int) -> None:
    verts[st[_V_OFF]] = v
    st[_V_OFF] = (st[_V_OFF] + 1) & 15
    st[_V_N] = min(st[_V_N] + 1, 16)


@jit
def _push_edge(st: np.ndarray, edges: np.ndarray, a: int, b: int) -> None:
    edges[st[_E_OFF], 0] = a
    edges[st[_E_OFF], 1] = b
    st[_E_OFF] = (st[_E_OFF] + 1) & 15
    st[_E_N] = min(st[_E_N] + 1, 16)


@jit
def _new_vertex(st: np.ndarray) -> int:
    v = st[_NEXT]
    st[_NEXT] = (v + 1) & 0xFFFFFFFF
    return v


@jit
def _explicit_vertex(src: np.ndarray, end: int, st: np.ndarray) -> int:
    """An index coded as a zigzag delta from `last` (updates `last`); -1 when the data ends."""
    v, pos = _varint(src, st[_POS], end)
    if pos < 0:
        return pos
    st[_POS] = pos
    st[_LAST] = (st[_LAST] + ((-(v & 1)) ^ (v >> 1))) & 0xFFFFFFFF
    return st[_LAST]


@jit
def _edge_triangle(code: int, src: np.ndarray, end: int, st: np.ndarray, edges: np.ndarray,
                   verts: np.ndarray, tri: np.ndarray) -> int:
    """Codes 0xX0-0xXf (X < 15): a recent edge plus a new, recent, adjacent or coded vertex."""
    x = code >> 4
    if x >= st[_E_N]:
        return -6
    a = edges[(st[_E_OFF] - 1 - x) & 15, 0]
    b = edges[(st[_E_OFF] - 1 - x) & 15, 1]
    y = code & 15
    if y == 0:
        c = _new_vertex(st)
    elif y < 13:
        if y >= st[_V_N]:
            return -6
        c = verts[(st[_V_OFF] - 1 - y) & 15]
    elif y < 15:
        c = (st[_LAST] + (1 if y == 14 else -1)) & 0xFFFFFFFF
        st[_LAST] = c
    else:
        c = _explicit_vertex(src, end, st)
        if c < 0:
            return c
    if y == 0 or y >= 13:
        _push_vertex(st, verts, c)
    _push_edge(st, edges, c, b)
    _push_edge(st, edges, a, c)
    tri[0], tri[1], tri[2] = a, b, c
    return 0


@jit
def _free_triangle(code: int, src: np.ndarray, end: int, aux: np.ndarray, st: np.ndarray,
                   edges: np.ndarray, verts: np.ndarray, tri: np.ndarray) -> int:
    """Codes 0xf0-0xff: three vertices, each new, recent or coded, through a code table byte."""
    if code < 0xFE:
        zw = np.int64(aux[code & 15])
    else:
        if st[_POS] >= end:
            return -1
        zw = np.int64(src[st[_POS]])
        st[_POS] += 1
        if zw == 0:
            st[_NEXT] = 0
    a = _explicit_vertex(src, end, st) if code == 0xFF else _new_vertex(st)
    if a < 0:
        return a
    tri[0] = a
    for k in range(2):
        sel = (zw >> 4) if k == 0 else (zw & 15)
        if sel == 0:
            tri[k + 1] = _new_vertex(st)
        elif sel < 15:
            if sel > st[_V_N]:
                return -6
            tri[k + 1] = verts[(st[_V_OFF] - sel) & 15]
        else:
            tri[k + 1] = _explicit_vertex(src, end, st)
            if tri[k + 1] < 0:
                return tri[k + 1]
    _push_vertex(st, verts, a)
    for k in range(2):
        sel = (zw >> 4) if k == 0 else (zw & 15)
        if sel == 0 or sel == 15:
            _push_vertex(st, verts, tri[k + 1])
    _push_edge(st, edges, tri[1], tri[0])
    _push_edge(st, edges, tri[2], tri[1])
    _push_edge(st, edges, tri[0], tri[2])
    return 0


@jit
def _decode_triangles(src: np.ndarray, count: int, out: np.ndarray) -> int:
    size = src.shape[0]
    ntri = count // 3
    if size < 1 or src[0] != 0xE1:
        return -3
    if size < 1 + ntri + 16:
        return -1
    aux = src[size - 16:]
    if aux[14] != 0 or aux[15] != 0:
        return -5
    for i in range(16):
        if (aux[i] >> 4) == 15 or (aux[i] & 15) == 15:
            return -5
    end = size - 16
    st = np.zeros(7, dtype=np.int64)
    st[_POS] = 1 + ntri
    edges = np.zeros((16, 2), dtype=np.int64)
    verts = np.zeros(16, dtype=np.int64)
    tri = np.zeros(3, dtype=np.int64)
    for t in range(ntri):
        code = np.int64(src[1 + t])
        if code < 0xF0:
            status = _edge_triangle(code, src, end, st, edges, verts, tri)
        else:
            status = _free_triangle(code, src, end, aux, st, edges, verts, tri)
        if status < 0:
            return status
        out[3 * t] = tri[0]
        out[3 * t + 1] = tri[1]
        out[3 * t + 2] = tri[2]
    return 0 if st[_POS] == end else -2


def decode_triangles(data: bytes | memoryview | np.ndarray, count: int, stride: int
                     ) -> np.ndarray:
    """Mode TRIANGLES: `count` indices (a multiple of 3) of `stride` 2 or 4, as uint8 bytes."""
    if stride not in (2, 4):
        raise MeshoptError(f"TRIANGLES byteStride {stride} is not 2 or 4")
    if count % 3:
        raise MeshoptError(f"TRIANGLES count {count} is not a multiple of 3")
    out = np.empty(count, dtype=np.uint32)
    _raise(_decode_triangles(np.frombuffer(data, dtype=np.uint8), count, out),
           "TRIANGLES stream")
    return _narrow(out, stride)


# --- mode 2: indices ----------------------------------------------------------------------------

@jit
def _decode_indices(src: np.ndarray, count: int, out: np.ndarray) -> int:
    size = src.shape[0]
    if size < 1 or src[0] != 0xD1:
        return -3
    if size < 1 + 4:
        return -1
    end = size - 4
    pos = 1
    last = np.zeros(2, dtype=np.int64)
    for i in range(count):
        v, pos = _varint(src, pos, end)
        if pos < 0:
            return pos
        base = v & 1
        delta = (-((v >> 1) & 1)) ^ (v >> 2)
        last[base] = (last[base] + delta) & 0xFFFFFFFF
        out[i] = last[base]
    return 0 if pos == end else -2


def decode_indices(data: bytes | memoryview | np.ndarray, count: int, stride: int
                   ) -> np.ndarray:
    """Mode INDICES: `count` indices of `stride` 2 or 4 bytes, as uint8 bytes."""
    if stride not in (2, 4):
        raise MeshoptError(f"INDICES byteStride {stride} is not 2 or 4")
    out = np.empty(count, dtype=np.uint32)
    _raise(_decode_indices(np.frombuffer(data, dtype=np.uint8), count, out), "INDICES stream")
    return _narrow(out, stride)


def _narrow(indices: np.ndarray, stride: int) -> np.ndarray:
    """Indices as the bytes of little-endian uint16 (with wraparound) or uint32."""
    kind = "<u2" if stride == 2 else "<u4"
    return indices.astype(kind).view(np.uint8)


# --- filters (appendix B) -----------------------------------------------------------------------

def unfilter(data: np.ndarray, name: str, count: int, stride: int) -> None:
    """Apply filter `name` in place to `count` decoded elements of `stride` bytes (uint8)."""
    if name == "NONE":
        return
    allowed = {"OCTAHEDRAL": (4, 8), "QUATERNION": (8,), "COLOR": (4, 8)}
    if name in allowed and stride not in allowed[name]:
        raise MeshoptError(f"filter {name} needs byteStride {allowed[name]}, got {stride}")
    if name == "EXPONENTIAL":
        if stride % 4:
            raise MeshoptError(f"filter EXPONENTIAL needs a byteStride divisible by 4, got "
                               f"{stride}")
        _exponential(data.view("<i4"))
        return
    lanes = data.view("i1" if stride == 4 else "<i2").reshape(count, 4)
    if name == "OCTAHEDRAL":
        _octahedral(lanes, 127 if stride == 4 else 32767)
    elif name == "QUATERNION":
        _quaternion(lanes)
    elif name == "COLOR":
        _color(data.view("u1" if stride == 4 else "<u2").reshape(count, 4), lanes)
    else:
        raise MeshoptError(f"unknown filter {name!r}")


def _octahedral(v: np.ndarray, one_max: int) -> None:
    """Unit vectors from octahedral (x, y) with K-bit 1.0 in z; w passes through."""
    f = v[:, :3].astype(np.float32)
    x, y, z = f[:, 0], f[:, 1], f[:, 2] - (np.abs(f[:, 0]) + np.abs(f[:, 1]))
    t = np.minimum(z, np.float32(0))
    x = x + np.where(x >= 0, t, -t)
    y = y + np.where(y >= 0, t, -t)
    length2 = x * x + (y * y + z * z)
    s = np.float32(one_max) / np.sqrt(length2)
    with np.errstate(invalid="ignore"):  # a zero vector: unspecified by the format, kept finite
        v[:, 0] = _round_int(x * s)
        v[:, 1] = _round_int(y * s)
        v[:, 2] = _round_int(z * s)


def _quaternion(v: np.ndarray) -> None:
    """Unit quaternions from three K-bit components and the index of the dropped largest.

    Computed as the reference decoder does, in the components' own fixed-point scale: w is
    sqrt(2 s^2 - (x^2 + (y^2 + z^2))) for s the K-bit 1.0, and one float32 factor
    (32767 / sqrt 2) / s brings all four to int16 (the float32 operation order decides the
    last bit of the result)."""
    s = (v[:, 3].astype(np.int32) | 3).astype(np.float32)
    x, y, z = (v[:, k].astype(np.float32) for k in range(3))
    ww = s * (s + s) - (x * x + (y * y + z * z))
    w = np.sqrt(np.maximum(ww, np.float32(0)))
    ss = (np.float32(32767) / np.sqrt(np.float32(2))) / s
    comps = np.stack([_round_int(w * ss), _round_int(x * ss), _round_int(y * ss),
                      _round_int(z * ss)], axis=1)
    rot = (v[:, 3].astype(np.int64) & 3)[:, None]
    cols = (np.arange(4)[None, :] + rot) % 4
    out = np.empty_like(v)
    np.put_along_axis(out, cols, comps.astype(v.dtype), axis=1)
    v[:] = out


def _exponential(words: np.ndarray) -> None:
    """2^e * m for an 8-bit signed exponent above a 24-bit signed mantissa, exactly."""
    e = (words >> 24).astype(np.int32)
    m = ((words << 8) >> 8).astype(np.float32)
    with np.errstate(over="ignore"):  # an exponent past float32 (unspecified): inf
        words[:] = np.ldexp(m, e).astype(np.float32).view("<i4")


def _color(unsigned: np.ndarray, signed: np.ndarray) -> None:
    """RGBA from YCoCg with a K-1-bit alpha whose top set bit gives K."""
    y = unsigned[:, 0].astype(np.int64)
    co = signed[:, 1].astype(np.int64)
    cg = signed[:, 2].astype(np.int64)
    alpha = unsigned[:, 3].astype(np.int64)
    top = np.floor(np.log2(np.maximum(alpha, 1))).astype(np.int64)
    top = np.where(alpha > 0, top, 0)
    scale_max = (np.int64(1) << (top + 1)) - 1
    a = alpha & (scale_max >> 1)
    a = (a << 1) | (a & 1)
    n_max = np.float32(255 if unsigned.dtype.itemsize == 1 else 65535)
    ss = n_max / scale_max.astype(np.float32)
    rgba = [y + co - cg, y + cg, y - co - cg, a]
    for k, comp in enumerate(rgba):
        unsigned[:, k] = _round_int(comp.astype(np.float32) * ss).astype(unsigned.dtype)


def _round_int(x: np.ndarray) -> np.ndarray:
    """Float32 to the nearest integer (ties to even, as the reference's float snap does), kept
    finite for unspecified inputs (NaN from a zero vector becomes 0)."""
    return np.nan_to_num(np.rint(x), nan=0.0, posinf=0.0, neginf=0.0).astype(np.int64)
