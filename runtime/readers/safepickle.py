"""Read pickles (and pickled ``.npy`` files) without ever running code from them.

Motion tools save pickles: AIST++ and 3DPW ``.pkl`` (3DPW from Python 2, hence ``latin1``),
TalkSHOW ``.pkl``, and TRAM's ``np.save`` of a dict (a ``.npy`` whose payload is a pickle).
``pickle.load`` would call whatever a file names (``os.system`` via ``__reduce__``), so
:func:`load_pickle` resolves only the few globals that rebuild plain data: numpy arrays, numpy
dtypes and scalars, ``_codecs.encode`` (how Python 3 pickles bytes), ``OrderedDict``. Every
other global is refused *before* anything is called. What comes back holds dicts, lists,
tuples, str/bytes/numbers and numeric numpy arrays only: numpy object arrays are refused, except
the 0-d one ``np.save`` wraps a dict in, which is unwrapped.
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
        return (f"{path}: pickle: holds torch objects ({what}); refused without running it; "
                "re-save the dict with numpy arrays (tensor.numpy()) and np.save")
    return (f"{path}: pickle: refers to {what}, which plain motion data never needs (it could run code); "
            "refused without running it; pass the file the tool wrote, or re-save it with numpy arrays only")


def loads(path, blob: bytes):
    """Unpickle ``blob`` (read from ``path``, named in errors) into plain data, or raise MotionError."""
    try:
        value = _Unpickler(io.BytesIO(blob), encoding="latin1").load()
        if isinstance(value, np.ndarray) and value.dtype.kind == "O" and value.shape == ():
            value = value.item()  # np.save of a dict: a 0-d object array around it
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


def load_pickled_npy(path):
    """The object a ``.npy`` of dtype object holds (``np.save(path, dict)``), restricted as above."""
    with open(path, "rb") as f:
        dtype = _npy_dtype(f, path)
        offset = f.tell()
    if not dtype.hasobject:
        raise MotionError(f"{path}: file: holds a plain array, not a pickled object; pass it as an array motion")
    return loads(path, _read_capped(path, offset))
