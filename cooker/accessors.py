"""Decode glTF accessors into numpy arrays, vectorized, with every bound checked first.

Invariants:
* No Python loop per element: a strided view is laid over the buffer bytes and copied once.
* Before any view is made, the accessor's last byte is proven to lie inside its buffer view and
  the view inside its buffer; counts are compared with `Limits.max_accessor_elements` before
  anything is allocated (an accessor without a buffer view is zeros of `count` elements).
* `normalized` integers become floats by the glTF rule (signed: max(c / (2^(b-1) - 1), -1),
  unsigned: c / (2^b - 1)), computed in float64 and rounded once to float32.
* Sparse substitution happens after the base decode, indices range-checked.
* A meshopt-compressed buffer view (EXT/KHR_meshopt_compression) is decoded once, when an
  accessor first reads it, into `count x byteStride` bytes that then stand for the view: its
  size was checked at load (`gltf_io.meshopt_views`) and is charged to the budget before the
  decode allocates it; a corrupt stream is E_MESHOPT.
* Each accessor is decoded, converted to float32 and widened to int64 indices at most once
  (cached, read-only): a thousand primitives sharing one accessor hold one copy, and the bytes
  decoded over the document are charged to a `MemoryBudget` of `Limits.max_memory` first.
"""

from __future__ import annotations

import numpy as np

from .errors import Code
from .gltf_io import Document, MemoryBudget

COMPONENT_DTYPES: dict[int, np.dtype] = {
    5120: np.dtype("i1"),
    5121: np.dtype("u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
INDEX_COMPONENT_TYPES = (5121, 5123, 5125)


_BLOCK = 1 << 16
"""Elements per block of a float64 temporary: no float64 copy of a whole accessor is made."""


def _normalized_floats(raw: np.ndarray) -> np.ndarray:
    """Normalized integers as float32 by the glTF rule, in float64 a block of rows at a time
    (the same rounding as one whole-array pass, without its 8 bytes per component)."""
    bits = raw.dtype.itemsize * 8
    signed = raw.dtype.kind == "i"
    scale = float((1 << (bits - 1)) - 1) if signed else float((1 << bits) - 1)
    out = np.empty(raw.shape, dtype=np.float32)
    for lo in range(0, raw.shape[0], _BLOCK):
        block = raw[lo:lo + _BLOCK] / scale
        out[lo:lo + _BLOCK] = np.maximum(block, -1.0) if signed else block
    return out


def _int_field(doc: Document, value: object, pointer: str, *, default: int | None = None,
               minimum: int = 0) -> int:
    if value is None and default is not None:
        return default
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise doc.error(Code.SCHEMA, pointer, f"must be an integer >= {minimum}, got {value!r}")
    return value


class AccessorReader:
    """Decodes accessors of one document, caching each (primitives often share accessors)."""

    def __init__(self, doc: Document) -> None:
        self.doc = doc
        self._raw: dict[int, np.ndarray] = {}
        self._floats: dict[int, np.ndarray] = {}
        self._indices: dict[int, np.ndarray] = {}
        self._decoded_views: dict[int, memoryview] = {}
        self._provided: dict[int, object] = {}
        # Its own budget: validate decodes every accessor, referenced or not, besides the cook.
        self.decoded = MemoryBudget(doc.limits.max_memory, str(doc.path))

    def provide(self, index: int, arr: np.ndarray, source: object) -> None:
        """Make `arr` (count, components), in the accessor's component type, the data of
        accessor `index`: a Draco primitive's accessors have no storage of their own, their
        data is what the primitive's blob decodes to (`source` names that blob)."""
        previous = self._provided.get(index)
        if previous == source:
            return
        if previous is not None:
            raise self.doc.error(Code.DRACO, f"/accessors/{index}", "the accessor is the "
                                 "decoded data of two different Draco blobs")
        arr.flags.writeable = False
        self._raw[index] = arr
        self._floats.pop(index, None)
        self._indices.pop(index, None)
        self._provided[index] = source

    def source_of(self, index: int) -> object | None:
        """What `provide` made accessor `index`'s data from; None when it reads its own."""
        return self._provided.get(index)

    def view_bytes(self, view_index: object, pointer: str) -> memoryview:
        """The bytes of a buffer view (decoded, for a meshopt-compressed one), bounds checked."""
        return self._buffer_view(view_index, pointer)[0]

    def count(self, index: int, pointer: str) -> int:
        acc = self._accessor(index, pointer)
        return _int_field(self.doc, acc.count, f"/accessors/{index}/count", minimum=1)

    def raw(self, index: int, pointer: str) -> np.ndarray:
        """(count, components) array in the accessor's own component type (read-only)."""
        if index not in self._raw:
            arr = self._decode(index, pointer)
            arr.flags.writeable = False
            self._raw[index] = arr
        return self._raw[index]

    def floats(self, index: int, pointer: str) -> np.ndarray:
        """(count, components) float32, normalized integers mapped by the glTF rule."""
        acc = self._accessor(index, pointer)
        raw = self.raw(index, pointer)
        if raw.dtype == np.float32:
            return raw
        if index not in self._floats:
            # float64 temporaries (a block at a time), then the float32 result
            self.decoded.charge(raw.size * 12, f"/accessors/{index}", "converting the accessor")
            out = _normalized_floats(raw) if acc.normalized else raw.astype(np.float32)
            out.flags.writeable = False
            self._floats[index] = out
        return self._floats[index]

    def indices(self, index: int, pointer: str) -> np.ndarray:
        """Index accessor as a flat int64 array; must be SCALAR of an unsigned type."""
        acc = self._accessor(index, pointer)
        if acc.type != "SCALAR" or acc.componentType not in INDEX_COMPONENT_TYPES:
            raise self.doc.error(Code.ACCESSOR, f"/accessors/{index}", "indices must be SCALAR "
                                 "UNSIGNED_BYTE/SHORT/INT")
        if index not in self._indices:
            raw = self.raw(index, pointer)  # no bufferView: all zeros, legal, all degenerate
            self.decoded.charge(raw.shape[0] * 8, f"/accessors/{index}", "widening the indices")
            out = raw[:, 0].astype(np.int64)
            out.flags.writeable = False
            self._indices[index] = out
        return self._indices[index]

    def _accessor(self, index: object, pointer: str):  # noqa: ANN202 - pygltflib type
        accessors = self.doc.gltf.accessors or []
        if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < len(
                accessors):
            raise self.doc.error(Code.REFERENCE, pointer, f"accessor {index!r} does not exist "
                                 f"({len(accessors)} accessors)")
        return accessors[index]

    def checked_count(self, index: int, pointer: str) -> int:
        """The element count of an accessor whose layout is proven to fit its storage (types,
        the element limit, the buffer view's bounds) without decoding it: what a memory
        estimate may trust, since a count larger than its data is refused here first."""
        acc, ptr, dtype, ncomp, count = self._layout(index, pointer)
        if acc.bufferView is not None:
            self._strided(acc, ptr, dtype, ncomp, count)
        return count

    def _layout(self, index: int, pointer: str) -> tuple:
        """(accessor, pointer, dtype, components, count), each checked."""
        doc = self.doc
        acc = self._accessor(index, pointer)
        ptr = f"/accessors/{index}"
        ctype = acc.componentType
        dtype = COMPONENT_DTYPES.get(ctype) if isinstance(ctype, int) else None
        if dtype is None:
            raise doc.error(Code.SCHEMA, f"{ptr}/componentType",
                            f"unknown componentType {acc.componentType!r}")
        ncomp = TYPE_COMPONENTS.get(acc.type) if isinstance(acc.type, str) else None
        if ncomp is None:
            raise doc.error(Code.SCHEMA, f"{ptr}/type", f"unknown type {acc.type!r}")
        if acc.type.startswith("MAT") and dtype.itemsize < 4:
            raise doc.error(Code.ACCESSOR, ptr, "byte/short matrices (column padding) are not "
                            "geometry and are not supported")
        count = _int_field(doc, acc.count, f"{ptr}/count", minimum=1)
        if count > doc.limits.max_accessor_elements:
            raise doc.error(Code.LIMIT, f"{ptr}/count", f"{count} elements, limit "
                            f"{doc.limits.max_accessor_elements} (raise with --max-elements)")
        return acc, ptr, dtype, ncomp, count

    def _decode(self, index: int, pointer: str) -> np.ndarray:
        acc, ptr, dtype, ncomp, count = self._layout(index, pointer)
        # the elements, and a float64 working copy (validate's bounds, the cook's conversions)
        self.decoded.charge(count * ncomp * (dtype.itemsize + 8), f"{ptr}/count",
                            f"decoding {count} {acc.type} elements")
        if acc.bufferView is None:
            out = np.zeros((count, ncomp), dtype=dtype)
        else:
            out = self._view_elements(acc, ptr, dtype, ncomp, count)
        if acc.sparse is not None:
            self._apply_sparse(acc, ptr, dtype, ncomp, count, out)
        return out

    def _buffer_view(self, view_index: object, ptr: str) -> tuple[memoryview, int | None]:
        doc = self.doc
        views = doc.gltf.bufferViews or []
        if not isinstance(view_index, int) or isinstance(view_index, bool) or not (
                0 <= view_index < len(views)):
            raise doc.error(Code.REFERENCE, ptr, f"bufferView {view_index!r} does not exist")
        view = views[view_index]
        vptr = f"/bufferViews/{view_index}"
        if view_index in doc.meshopt:
            return self._meshopt_view(view_index, vptr)
        buffer_index = view.buffer
        if type(buffer_index) is not int or not 0 <= buffer_index < len(doc.buffers):
            raise doc.error(Code.REFERENCE, f"{vptr}/buffer", f"buffer {buffer_index!r} does not "
                            "exist")
        offset = _int_field(doc, view.byteOffset, f"{vptr}/byteOffset", default=0)
        length = _int_field(doc, view.byteLength, f"{vptr}/byteLength", minimum=1)
        buf = doc.buffers[buffer_index]
        if offset + length > len(buf):
            raise doc.error(Code.BUFFER_BOUNDS, vptr, f"bytes {offset}..{offset + length} exceed "
                            f"buffer {buffer_index} ({len(buf)} bytes)")
        stride = view.byteStride
        if stride is not None:
            stride = _int_field(doc, stride, f"{vptr}/byteStride", minimum=1)
        return buf[offset:offset + length], stride

    def _meshopt_view(self, view_index: int, vptr: str) -> tuple[memoryview, int | None]:
        """A compressed view's decoded bytes (decoded on first use) and its byteStride."""
        doc = self.doc
        view = doc.gltf.bufferViews[view_index]
        stride = view.byteStride
        if stride is not None:
            stride = _int_field(doc, stride, f"{vptr}/byteStride", minimum=1)
        if view_index in self._decoded_views:
            return self._decoded_views[view_index], stride
        mv = doc.meshopt[view_index]
        eptr = f"{vptr}/extensions/{mv.extension}"
        source = doc.buffers[mv.buffer]
        if mv.byte_offset + mv.byte_length > len(source):
            raise doc.error(Code.BUFFER_BOUNDS, eptr, f"compressed bytes {mv.byte_offset}.."
                            f"{mv.byte_offset + mv.byte_length} exceed buffer {mv.buffer} "
                            f"({len(source)} bytes)")
        self.decoded.charge(mv.count * mv.stride, f"{eptr}/count",
                            f"decoding {mv.count} x {mv.stride} meshopt bytes")
        from . import meshopt_decode  # numba loads with the first compressed view only

        data = source[mv.byte_offset:mv.byte_offset + mv.byte_length]
        decode = {"ATTRIBUTES": meshopt_decode.decode_attributes,
                  "TRIANGLES": meshopt_decode.decode_triangles,
                  "INDICES": meshopt_decode.decode_indices}[mv.mode]
        try:
            out = decode(data, mv.count, mv.stride)
            meshopt_decode.unfilter(out, mv.filter, mv.count, mv.stride)
        except meshopt_decode.MeshoptError as exc:
            raise doc.error(Code.MESHOPT, eptr, str(exc)) from None
        out.flags.writeable = False
        self._decoded_views[view_index] = memoryview(out)
        return self._decoded_views[view_index], stride

    def _view_elements(self, acc, ptr: str, dtype: np.dtype, ncomp: int,  # noqa: ANN001
                       count: int) -> np.ndarray:
        data, offset, stride = self._strided(acc, ptr, dtype, ncomp, count)
        view = np.ndarray((count, ncomp), dtype=dtype, buffer=data, offset=offset,
                          strides=(stride, dtype.itemsize))
        return np.array(view, dtype=dtype, copy=True)

    def _strided(self, acc, ptr: str, dtype: np.dtype, ncomp: int,  # noqa: ANN001
                 count: int) -> tuple[memoryview, int, int]:
        """(view bytes, byte offset, stride) of `count` elements, proven inside the view."""
        data, stride = self._buffer_view(acc.bufferView, f"{ptr}/bufferView")
        offset = _int_field(self.doc, acc.byteOffset, f"{ptr}/byteOffset", default=0)
        elem = dtype.itemsize * ncomp
        stride = stride or elem
        if stride < elem:
            raise self.doc.error(Code.BUFFER_BOUNDS, ptr, f"byteStride {stride} is smaller than "
                                 f"the {elem}-byte element")
        end = offset + stride * (count - 1) + elem
        if end > len(data):
            raise self.doc.error(Code.BUFFER_BOUNDS, ptr, f"{count} elements at stride {stride} "
                                 f"from byte {offset} need {end} bytes; the buffer view has "
                                 f"{len(data)}")
        return data, offset, stride

    def _apply_sparse(self, acc, ptr: str, dtype: np.dtype, ncomp: int,  # noqa: ANN001
                      count: int, out: np.ndarray) -> None:
        doc = self.doc
        sp = acc.sparse
        sptr = f"{ptr}/sparse"
        n = _int_field(doc, sp.count, f"{sptr}/count", minimum=1)
        if n > count:
            raise doc.error(Code.SCHEMA, f"{sptr}/count", f"{n} sparse elements > count {count}")
        if sp.indices is None or sp.values is None:
            raise doc.error(Code.SCHEMA, sptr, "sparse needs indices and values")
        self.decoded.charge(n * (16 + dtype.itemsize * ncomp), f"{sptr}/count",
                            f"{n} sparse substitutions")
        ictype = sp.indices.componentType
        itype = COMPONENT_DTYPES.get(ictype) if isinstance(ictype, int) else None
        if sp.indices.componentType not in INDEX_COMPONENT_TYPES or itype is None:
            raise doc.error(Code.ACCESSOR, f"{sptr}/indices/componentType",
                            "sparse indices must be UNSIGNED_BYTE/SHORT/INT")
        idx = self._packed(sp.indices.bufferView, sp.indices.byteOffset, itype, 1, n,
                           f"{sptr}/indices")[:, 0].astype(np.int64)
        if np.any(idx >= count):
            raise doc.error(Code.INDEX_RANGE, f"{sptr}/indices", f"sparse index {int(idx.max())} "
                            f">= accessor count {count}")
        vals = self._packed(sp.values.bufferView, sp.values.byteOffset, dtype, ncomp, n,
                            f"{sptr}/values")
        out[idx] = vals

    def _packed(self, view_index: object, byte_offset: object, dtype: np.dtype, ncomp: int,
                n: int, ptr: str) -> np.ndarray:
        data, _ = self._buffer_view(view_index, f"{ptr}/bufferView")
        offset = _int_field(self.doc, byte_offset, f"{ptr}/byteOffset", default=0)
        nbytes = dtype.itemsize * ncomp * n
        if offset + nbytes > len(data):
            raise self.doc.error(Code.BUFFER_BOUNDS, ptr, f"{nbytes} bytes from {offset} exceed "
                                 f"the {len(data)}-byte buffer view")
        return np.frombuffer(data, dtype=dtype, count=ncomp * n, offset=offset).reshape(n, ncomp)
