"""The reference's stored start states of its layout tasks, read without torch.

LIBERO-Plus keeps one state per layout task in `init_files/libero_newobj/<suite>/<task name>.pruned_init`
(benchmark `get_task_init_states`, which calls `torch.load`): a torch zip archive whose `data.pkl` pickles
a numpy array, the flattened MuJoCo state [time, qpos, qvel] of the reference's model for that task. Only
numpy's own reconstruction functions are allowed to run while unpickling, so a file can build arrays and
nothing else.
"""
from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

INIT_DIR = Path("init_files") / "libero_newobj"
_ALLOWED_MODULES = ("numpy", "_codecs")     # ndarray / dtype reconstruction and its byte-string decoding


class _ArraysOnly(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if module.split(".")[0] in _ALLOWED_MODULES:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing {module}.{name}: a start-state file holds numpy arrays only")


def state_path(pkg: Path, suite: str, task_name: str) -> Path:
    """Where the reference keeps a layout task's start state (pkg: <checkout>/libero/libero)."""
    return pkg / INIT_DIR / suite / f"{task_name}.pruned_init"


def read_state(path: str | Path) -> np.ndarray:
    """The flattened state [1 + nq + nv] float64 of one .pruned_init file (a torch zip archive or a plain
    pickle of a numpy array, [N, D] with N = 1 accepted)."""
    raw = Path(path).read_bytes()
    if zipfile.is_zipfile(io.BytesIO(raw)):
        with zipfile.ZipFile(io.BytesIO(raw)) as z:
            pkl = [n for n in z.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
            if len(pkl) != 1:
                raise ValueError(f"{path}: expected one data.pkl in the archive, found {len(pkl)}")
            raw = z.read(pkl[0])
    obj = _ArraysOnly(io.BytesIO(raw)).load()
    state = np.asarray(obj, dtype=np.float64)
    if state.ndim == 2 and state.shape[0] == 1:
        state = state[0]
    if state.ndim != 1 or state.size < 2 or not np.all(np.isfinite(state)):
        raise ValueError(f"{path}: not one finite flattened state (shape {np.shape(obj)})")
    return state


def write_state(path: str | Path, state: np.ndarray) -> Path:
    """A .pruned_init in the reference's layout (torch's zip archive around a pickled array): for tests and
    constructed checkouts."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stem = path.name.removesuffix(".pruned_init")
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{stem}/data.pkl", pickle.dumps(np.asarray(state, np.float64), protocol=2))
        z.writestr(f"{stem}/byteorder", "little")
        z.writestr(f"{stem}/version", "3\n")
    return path
