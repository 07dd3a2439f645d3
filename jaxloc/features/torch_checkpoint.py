"""Read PyTorch checkpoints (``torch.save`` files) into numpy arrays without PyTorch.

Both on-disk layouts are supported:

* the zip layout (torch >= 1.6): ``<prefix>/data.pkl`` is a pickle whose tensors refer by
  persistent id ``('storage', StorageType, key, location, numel)`` to raw little-endian bytes in
  ``<prefix>/data/<key>``;
* the legacy layout (torch < 1.6, e.g. the original R2D2 checkpoints): five pickles back to back
  (magic number, protocol version, system info, the object, the list of storage keys) followed by
  each storage as an int64 element count and its raw bytes, in the order of that key list.

Unpickling is restricted: :class:`_RestrictedUnpickler` resolves only the few globals a state dict
needs (``collections.OrderedDict``, ``torch._utils._rebuild_tensor_v2`` / ``_rebuild_tensor`` /
``_rebuild_parameter``, ``torch.<Type>Storage``), each mapped to a local stand-in; any other global
(i.e. arbitrary code) is refused with a :class:`~jaxloc.errors.JaxlocError`. Nothing from torch is
imported or executed.
"""

from __future__ import annotations

import collections
import io
import pickle
import struct
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from jaxloc.errors import JaxlocError

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
    "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}


class _StorageType:
    """Stand-in for ``torch.FloatStorage`` and friends: just a dtype."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = np.dtype(_STORAGE_DTYPES[name]).newbyteorder("<")


class _Storage:
    """A flat typed buffer; ``data`` is filled once the bytes are read (legacy: after the pickle)."""

    def __init__(self, dtype: np.dtype, numel: int, root: "_Storage | None" = None, offset: int = 0):
        self.dtype, self.numel, self.root, self.offset = dtype, numel, root, offset
        self.data: np.ndarray | None = None

    def array(self) -> np.ndarray:
        if self.root is not None:
            return self.root.array()[self.offset:self.offset + self.numel]
        if self.data is None:
            raise JaxlocError("checkpoint: a tensor's storage bytes are missing; the file is "
                              "truncated or corrupt, re-download or re-save it")
        return self.data


class _TensorRef:
    """A tensor waiting for its storage bytes: (storage, element offset, shape, element strides)."""

    def __init__(self, storage: _Storage, offset: int, shape: tuple, stride: tuple):
        self.storage, self.offset, self.shape, self.stride = storage, int(offset), shape, stride

    def materialise(self) -> np.ndarray:
        flat = self.storage.array()
        shape = tuple(int(s) for s in self.shape)
        stride = tuple(int(s) for s in self.stride)
        if len(shape) != len(stride) or self.offset < 0:
            raise JaxlocError("checkpoint: malformed tensor metadata; the file is corrupt")
        if any(s == 0 for s in shape):
            return np.zeros(shape, flat.dtype)
        last = self.offset + sum((n - 1) * st for n, st in zip(shape, stride))
        if last >= flat.size or min(stride, default=0) < 0:
            raise JaxlocError("checkpoint: tensor extends past its storage; the file is corrupt")
        view = np.lib.stride_tricks.as_strided(flat[self.offset:], shape,
                                               tuple(st * flat.itemsize for st in stride))
        return np.array(view, dtype=flat.dtype.newbyteorder("="))


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False,
                       backward_hooks=None, metadata=None):
    if not isinstance(storage, _Storage):
        raise JaxlocError("checkpoint: tensor without a storage; the file is corrupt")
    return _TensorRef(storage, storage_offset, tuple(size), tuple(stride))


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _rebuild_tensor_v2(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that only knows the names needed to rebuild a dict of tensors."""

    def __init__(self, file, path: str, storages: dict[str, _Storage], zip_reader=None):
        super().__init__(file)
        self._path, self._storages, self._zip_reader = path, storages, zip_reader

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise JaxlocError(f"{self._path}: refusing to unpickle {module}.{name} (only tensor state "
                          "dicts are read); pass an original PyTorch checkpoint or an .npz")

    def persistent_load(self, pid: Any) -> Any:
        if (not isinstance(pid, tuple) or len(pid) < 5 or pid[0] != "storage"
                or not isinstance(pid[1], _StorageType)):
            raise JaxlocError(f"{self._path}: unexpected persistent id {str(pid)[:80]}; "
                              "not a PyTorch tensor checkpoint")
        storage_type, key, numel = pid[1], str(pid[2]), int(pid[4])
        if key not in self._storages:
            st = _Storage(storage_type.dtype, numel)
            if self._zip_reader is not None:
                st.data = self._zip_reader(key, storage_type.dtype, numel)
            self._storages[key] = st
        root = self._storages[key]
        view = pid[5] if len(pid) > 5 else None
        if view is not None:  # legacy storage view: (view_key, element offset, view numel)
            view_key, offset, view_size = view
            vkey = f"{key}/{view_key}"
            if vkey not in self._storages:
                self._storages[vkey] = _Storage(root.dtype, int(view_size), root, int(offset))
            return self._storages[vkey]
        return root


def _materialise(obj: Any) -> Any:
    if isinstance(obj, _TensorRef):
        return obj.materialise()
    if isinstance(obj, dict):
        out = type(obj)() if isinstance(obj, collections.OrderedDict) else {}
        for k, v in obj.items():
            out[k] = _materialise(v)
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(_materialise(v) for v in obj)
    return obj


def _load_zip(path: Path) -> Any:
    with zipfile.ZipFile(path) as zf:
        pkls = [n for n in zf.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkls) != 1:
            raise JaxlocError(f"{path}: zip without a single data.pkl; not a PyTorch checkpoint")
        prefix = pkls[0][: -len("data.pkl")]

        def read(key: str, dtype: np.dtype, numel: int) -> np.ndarray:
            name = f"{prefix}data/{key}"
            try:
                raw = zf.read(name)
            except KeyError:
                raise JaxlocError(f"{path}: storage {name} missing; the file is corrupt") from None
            if len(raw) < numel * dtype.itemsize:
                raise JaxlocError(f"{path}: storage {name} is truncated; the file is corrupt")
            return np.frombuffer(raw, dtype=dtype, count=numel)

        storages: dict[str, _Storage] = {}
        obj = _RestrictedUnpickler(io.BytesIO(zf.read(pkls[0])), str(path), storages, read).load()
        return _materialise(obj)


def _load_legacy(path: Path) -> Any:
    with open(path, "rb") as f:
        storages: dict[str, _Storage] = {}
        unpickle = lambda: _RestrictedUnpickler(f, str(path), storages).load()  # noqa: E731
        magic = unpickle()
        if magic != _LEGACY_MAGIC:
            raise JaxlocError(f"{path}: not a PyTorch checkpoint (bad magic number)")
        unpickle()  # protocol version
        unpickle()  # system info (endianness, type sizes)
        obj = unpickle()
        keys = unpickle()
        for key in keys:
            st = storages.get(str(key))
            if st is None:
                raise JaxlocError(f"{path}: storage {key} listed but never used; the file is corrupt")
            head = f.read(8)
            if len(head) != 8:
                raise JaxlocError(f"{path}: file ends inside storage {key}; it is truncated")
            (numel,) = struct.unpack("<q", head)
            raw = f.read(numel * st.dtype.itemsize)
            if numel < st.numel or len(raw) != numel * st.dtype.itemsize:
                raise JaxlocError(f"{path}: file ends inside storage {key}; it is truncated")
            st.data = np.frombuffer(raw, dtype=st.dtype, count=numel)
        return _materialise(obj)


def load_torch_checkpoint(path: str | Path) -> Any:
    """The object saved by ``torch.save`` at ``path``, with every tensor as a numpy array.

    Raises :class:`JaxlocError` (one line) for a missing, corrupt or non-tensor file.
    """
    path = Path(path)
    if not path.is_file():
        raise JaxlocError(f"{path}: checkpoint file not found; pass an existing .pt or .npz path")
    try:
        if zipfile.is_zipfile(path):
            return _load_zip(path)
        return _load_legacy(path)
    except JaxlocError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, KeyError, IndexError,
            AttributeError, struct.error, zipfile.BadZipFile, OverflowError, MemoryError) as e:
        raise JaxlocError(f"{path}: cannot read as a PyTorch checkpoint ({type(e).__name__}: "
                          f"{str(e)[:80]}); pass an original .pt file or an .npz") from None
