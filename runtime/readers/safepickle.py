"""Read pickles (and pickled ``.npy`` files) without ever running code from them.

Motion tools save pickles: AIST++ and 3DPW ``.pkl`` (3DPW from Python 2, hence ``latin1``),
TalkSHOW ``.pkl``, and TRAM's ``np.save`` of a dict (a ``.npy`` whose payload is a pickle).
``pickle.load`` would call whatever a file names (``os.system`` via ``__reduce__``), so
:func:`load_pickle` resolves only the few globals that rebuild plain data: numpy arrays, numpy
dtypes and scalars, ``_codecs.encode`` (how Python 3 pickles bytes), ``OrderedDict``, and torch
CPU tensors (TRAM's tracks hold them), rebuilt as numpy arrays from the storage bytes that
``pickle`` of a tensor embeds (a legacy ``torch.save`` stream of one storage) without torch. Every
other global is refused *before* anything is called. What comes back holds dicts, lists,
tuples, str/bytes/numbers and numeric numpy arrays only: numpy object arrays are refused, except
the 0-d one ``np.save`` wraps a dict in, which is unwrapped, and, where the caller asks for it
(``object_arrays=True``), a top-level object array such as ``np.save`` of a list of dicts (TRAM's
``masks.npy``: one COCO RLE dict per frame), returned as nested lists of its (checked) items.
The array itself is rebuilt by numpy's own ``ndarray.__setstate__`` from the list the pickle
holds, whose items the restricted unpickler has already made.
"""
from __future__ import annotations

import io
import os
import pickle
from collections.abc import Mapping

import numpy as np

from dwg.runtime.motion import MotionError

# Pickles larger than this are refused before reading (the largest 3DPW sequence is ~30 MB).
MAX_PICKLE_BYTES = 1 << 30
# dtype kinds an array may have: bool, ints, floats, complex, strings.
_DATA_KINDS = "biufcUS"
_NUMPY_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric", "numpy._core.numeric",
                  "numpy")


class PickleRefused(MotionError):
    """A pickle asks for something other than plain data; nothing from it was run."""


# torch.save's legacy stream starts with this number (torch/serialization.py MAGIC_NUMBER).
_TORCH_LEGACY_MAGIC = 0x1950a86a20f9469cfc6c
_TORCH_STORAGES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
                   "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
                   "ByteStorage": np.uint8, "BoolStorage": np.bool_}


class _TorchStorageType:
    """Stands for ``torch.<X>Storage`` in a pickle: the dtype of its elements."""

    def __init__(self, dtype):
        self.dtype = np.dtype(dtype)


class _NdarrayMarker:
    """Stands for ``numpy.ndarray`` in a pickle: only :func:`_reconstruct` accepts it."""


_NDARRAY = _NdarrayMarker()


def _reconstruct(subtype, shape, dtype):
    # numpy pickles an array as _reconstruct(ndarray, (0,), b'b') followed by __setstate__
    # (numpy's own, which only copies the raw bytes, or a list for object arrays).
    if subtype is not _NDARRAY:
        raise pickle.UnpicklingError("an array of a type other than numpy.ndarray")
    return np.ndarray((0,), np.uint8)


def _dtype(obj, align=False, copy=True):
    if not isinstance(obj, str):
        raise pickle.UnpicklingError(f"a numpy dtype built from {type(obj).__name__}")
    d = np.dtype(obj)
    if d.kind not in _DATA_KINDS + "O" or d.fields is not None:
        raise pickle.UnpicklingError(f"numpy dtype {obj!r}")
    return np.dtype(obj)


def _as_bytes(data):
    return data.encode("latin1") if isinstance(data, str) else bytes(data)


def _scalar(dtype, data):
    if not isinstance(dtype, np.dtype) or dtype.kind not in _DATA_KINDS:
        raise pickle.UnpicklingError("a numpy scalar that is not a number or string")
    raw = _as_bytes(data)
    if len(raw) != dtype.itemsize:
        raise pickle.UnpicklingError("a numpy scalar of the wrong size")
    return np.frombuffer(raw, dtype, count=1)[0]


def _frombuffer(buf, dtype, shape, order):
    if not isinstance(dtype, np.dtype) or dtype.kind not in _DATA_KINDS:
        raise pickle.UnpicklingError("a numpy buffer that is not numbers or strings")
    raw = _as_bytes(buf)
    shape = tuple(int(s) for s in shape)
    if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(raw):
        raise pickle.UnpicklingError("a numpy buffer whose size does not match its shape")
    return np.frombuffer(raw, dtype).reshape(shape, order="F" if order == "F" else "C").copy()


def _torch_storage(blob):
    """``torch.storage._load_from_bytes``: one storage in torch.save's legacy layout -> 1-d numpy array.

    The layout: pickles of the magic number, the protocol version and a sys-info dict; a pickle of
    the storage as a persistent id ('storage', type, key, location, numel, view); a pickle of the
    list of keys; then per key an int64 element count and the raw little-endian elements.
    """
    if not isinstance(blob, bytes):
        raise pickle.UnpicklingError("a torch storage that is not bytes")
    f = io.BytesIO(blob)
    magic, _protocol, info = (_Unpickler(f, encoding="latin1").load() for _ in range(3))
    if magic != _TORCH_LEGACY_MAGIC or not isinstance(info, dict) or not info.get("little_endian", False):
        raise pickle.UnpicklingError("a torch storage not in torch.save's little-endian legacy layout")
    ids = []

    class _Storages(_Unpickler):
        def persistent_load(self, pid):
            if (not isinstance(pid, tuple) or len(pid) < 5 or pid[0] != "storage"
                    or not isinstance(pid[1], _TorchStorageType) or (len(pid) > 5 and pid[5] is not None)):
                raise pickle.UnpicklingError("a torch storage id other than a whole CPU storage")
            ids.append(pid)
            return pid[2]

    key = _Storages(f, encoding="latin1").load()
    keys = _Unpickler(f, encoding="latin1").load()
    if len(ids) != 1 or keys != [key]:
        raise pickle.UnpicklingError("a torch storage stream holding other than one storage")
    dtype, numel = ids[0][1].dtype, int(ids[0][4])
    count = int.from_bytes(f.read(8), "little", signed=True)
    raw = f.read(count * dtype.itemsize) if 0 <= count == numel else b""
    if count != numel or len(raw) != numel * dtype.itemsize:
        raise pickle.UnpicklingError("a torch storage whose data is cut short")
    return np.frombuffer(raw, dtype).copy()


def _rebuild_tensor(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    """``torch._utils._rebuild_tensor_v2`` as numpy: a strided view of the storage, copied."""
    if not isinstance(storage, np.ndarray) or storage.ndim != 1:
        raise pickle.UnpicklingError("a torch tensor without a storage")
    size, stride, offset = tuple(int(n) for n in size), tuple(int(n) for n in stride), int(offset)
    if len(size) != len(stride) or offset < 0 or any(n < 0 for n in size) or any(s < 0 for s in stride):
        raise pickle.UnpicklingError("a torch tensor with a bad size or stride")
    if 0 in size:
        return np.zeros(size, storage.dtype)
    if offset + sum((n - 1) * s for n, s in zip(size, stride)) >= storage.size:
        raise pickle.UnpicklingError("a torch tensor reaching past its storage")
    view = np.lib.stride_tricks.as_strided(storage[offset:], size, tuple(s * storage.itemsize for s in stride))
    return np.array(view)


def _encode(text, encoding="latin1"):
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1", "utf-8", "utf8", "ascii"):
        raise pickle.UnpicklingError("_codecs.encode beyond text to bytes")
    return text.encode(encoding)


_ALLOWED = {
    ("_reconstruct",): _reconstruct, ("ndarray",): _NDARRAY, ("dtype",): _dtype, ("scalar",): _scalar,
    ("_frombuffer",): _frombuffer,
}


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module in _NUMPY_MODULES and (name,) in _ALLOWED:
            return _ALLOWED[(name,)]
        if (module, name) in (("_codecs", "encode"), ("codecs", "encode")):
            return _encode
        if (module, name) == ("collections", "OrderedDict"):
            return dict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if (module, name) == ("torch.storage", "_load_from_bytes"):
            return _torch_storage
        if module == "torch" and name in _TORCH_STORAGES:
            return _TorchStorageType(_TORCH_STORAGES[name])
        raise PickleRefused(f"{module}.{name}")

    def persistent_load(self, pid):
        raise PickleRefused("a persistent id (torch.save-style storage)")


def _check(value, depth=0):
    """Refuse anything but plain data in what was unpickled (numpy object arrays included)."""
    if depth > 32:
        raise pickle.UnpicklingError("data nested deeper than 32 levels")
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in _DATA_KINDS:
            raise PickleRefused(f"a numpy array of dtype {value.dtype} (object arrays can hold anything)")
    elif isinstance(value, Mapping):
        for k, v in value.items():
            _check(k, depth + 1)
            _check(v, depth + 1)
    elif isinstance(value, (list, tuple)):
        for v in value:
            _check(v, depth + 1)
    elif not isinstance(value, (str, bytes, int, float, complex, bool, type(None), np.generic)):
        raise PickleRefused(type(value).__name__)


def _refusal(path, what):
    if what.startswith("torch"):
        return (f"{path}: pickle: holds torch objects other than CPU tensors ({what}); refused without running "
                "it; re-save the dict with numpy arrays (tensor.numpy()) and np.save")
    return (f"{path}: pickle: refers to {what}, which plain motion data never needs (it could run code); "
            "refused without running it; pass the file the tool wrote, or re-save it with numpy arrays only")


def loads(path, blob: bytes, object_arrays: bool = False):
    """Unpickle ``blob`` (read from ``path``, named in errors) into plain data, or raise MotionError;
    ``object_arrays``: a top-level object array comes back as nested lists (module docstring)."""
    try:
        value = _Unpickler(io.BytesIO(blob), encoding="latin1").load()
        if isinstance(value, np.ndarray) and value.dtype.kind == "O" and value.shape == ():
            value = value.item()  # np.save of a dict: a 0-d object array around it
        elif isinstance(value, np.ndarray) and value.dtype.kind == "O" and object_arrays:
            value = value.tolist()  # np.save of a list of dicts: its items, checked below
        _check(value)
    except PickleRefused as e:
        raise PickleRefused(_refusal(path, str(e))) from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            MemoryError, OverflowError, UnicodeError) as e:
        reason = str(e).splitlines()[0][:120] if str(e) else type(e).__name__
        raise MotionError(f"{path}: pickle: not a readable data pickle ({reason}); "
                          "pass the file the tool wrote") from None
    return value


def _read_capped(path, offset=0):
    size = os.path.getsize(path)
    if size > MAX_PICKLE_BYTES:
        raise MotionError(f"{path}: file: {size} bytes is over the {MAX_PICKLE_BYTES} byte limit for pickles; "
                          "split the motion")
    with open(path, "rb") as f:
        f.seek(offset)
        return f.read()


def load_pickle(path):
    """A ``.pkl`` file's plain data (see the module docstring for what is accepted)."""
    return loads(path, _read_capped(path))


def _npy_dtype(f, path):
    try:
        version = np.lib.format.read_magic(f)
        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                       else np.lib.format.read_array_header_2_0)
        return read_header(f)[2]
    except ValueError as e:
        raise MotionError(f"{path}: file: broken .npy header ({str(e).splitlines()[0][:100]}); "
                          "re-save the motion") from None


def npy_holds_objects(path) -> bool:
    """Whether a ``.npy`` file's header declares an object array (then a pickle follows the header)."""
    with open(path, "rb") as f:
        return bool(_npy_dtype(f, path).hasobject)


def load_pickled_npy(path, object_arrays: bool = False):
    """The object a ``.npy`` of dtype object holds (``np.save(path, dict)``), restricted as above;
    ``object_arrays``: also accept an object array (``np.save`` of a list of dicts) as nested lists."""
    with open(path, "rb") as f:
        dtype = _npy_dtype(f, path)
        offset = f.tell()
    if not dtype.hasobject:
        raise MotionError(f"{path}: file: holds a plain array, not a pickled object; pass it as an array motion")
    return loads(path, _read_capped(path, offset), object_arrays)
