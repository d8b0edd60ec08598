"""LIBERO suites as batched MJX-warp environments."""
import os as _os


def set_warp_logging(verbose: bool) -> None:
    """Warp's banner and per-module load lines (INFO) on or off; warnings and errors stay."""
    try:
        import warp
    except ImportError:  # the export / CPU-reference parts work without warp
        return
    warp.config.log_level = warp.LOG_INFO if verbose else warp.LOG_WARNING


# Off by default so that command-line output stays readable; `--verbose` (eval.py, train.py) or
# EFFVLA_WARP_VERBOSE=1 turns them on.
set_warp_logging(bool(_os.environ.get("EFFVLA_WARP_VERBOSE")))
