"""The wire format between the driver and the sampling workers: pickle (protocol 5) with CPU
tensors as numpy arrays (see :mod:`safemeta.rollouts.backends._core`, whose names these are).
"""

from __future__ import annotations

import io
import pickle
from typing import Any

import numpy as np
import torch


def _tensor_from_numpy(array: np.ndarray, parameter: bool, requires_grad: bool):
    t = torch.from_numpy(array)
    if parameter:
        return torch.nn.Parameter(t, requires_grad=requires_grad)
    return t.requires_grad_(requires_grad) if requires_grad else t


class _Pickler(pickle.Pickler):
    """Pickles CPU tensors (and parameters) of numpy-compatible dtypes as numpy arrays."""

    def reducer_override(self, obj):
        cls = type(obj)
        if (cls is torch.Tensor or cls is torch.nn.Parameter) and obj.layout == torch.strided:
            if obj.device.type == "cpu" and obj.dtype in _NUMPY_DTYPES:
                array = obj.detach().numpy().copy()  # a copy: no view on a live parameter
                return _tensor_from_numpy, (array, cls is torch.nn.Parameter, obj.requires_grad)
        return NotImplemented


_NUMPY_DTYPES = {
    torch.float16,
    torch.float32,
    torch.float64,
    torch.int8,
    torch.int16,
    torch.int32,
    torch.int64,
    torch.uint8,
    torch.bool,
}


def dumps(obj: Any) -> bytes:
    """Pickle (protocol 5) with tensors as numpy arrays: raw bytes, no shared-memory handles."""
    buf = io.BytesIO()
    _Pickler(buf, protocol=5).dump(obj)
    return buf.getvalue()


def loads(data: bytes) -> Any:
    """Inverse of :func:`dumps`; only ever used on data from this sampler's own processes."""
    return pickle.loads(data)
