"""Read named variables from a MATLAB ``.mat`` file, v4/v5/v7 (scipy) or v7.3 (HDF5, h5py).

Arrays come back indexed as in MATLAB: ``array[i, j, k]`` is ``M(i+1, j+1, k+1)``. A v7.3 file
stores arrays column-major, so h5py sees every array with its axes reversed; they are
transposed back here.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import scipy.io

from etmvs_cli.errors import InputError


def load_mat_variables(path: str | Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Return ``{name: array}`` for each of ``names``; raise :class:`InputError` naming the file.

    Logical arrays come back as ``bool``; numbers keep their stored dtype.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    if h5py.is_hdf5(path):
        values = _load_hdf5(path, names)
    else:
        values = _load_classic(path, names)
    missing = [name for name in names if name not in values]
    if missing:
        found = ", ".join(sorted(values)) or "none of them"
        raise InputError(f"lacks the variable(s) {', '.join(missing)} (found: {found})", path)
    return values


def _load_classic(path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    try:
        content = scipy.io.loadmat(path, variable_names=list(names), mat_dtype=True)
    except (ValueError, TypeError, OSError, NotImplementedError, scipy.io.matlab.MatReadError) as exc:
        raise InputError(f"not a readable .mat file ({exc})", path) from None
    return {name: np.asarray(content[name]) for name in names if name in content}


def _load_hdf5(path: Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    values = {}
    try:
        with h5py.File(path, "r") as mat:
            for name in names:
                item = mat.get(name)
                if not isinstance(item, h5py.Dataset):
                    continue
                array = np.asarray(item[()]).T
                matlab_class = item.attrs.get("MATLAB_class", b"")
                if isinstance(matlab_class, bytes):
                    matlab_class = matlab_class.decode("ascii", errors="replace")
                values[name] = array.astype(bool) if matlab_class == "logical" else array
    except OSError as exc:
        raise InputError(f"not a readable v7.3 .mat file ({exc})", path) from None
    return values
