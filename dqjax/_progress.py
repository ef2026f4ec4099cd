"""The progress bar of long runs (sweeps, tuning, experiment batches): one place that picks it."""

from __future__ import annotations

from typing import Any


def progress_bar(*args: Any, **kwargs: Any) -> Any:
    """A ``tqdm`` bar: the notebook widget where ``ipywidgets`` is installed, the text bar
    elsewhere (``tqdm.auto`` alone prints "TqdmWarning: IProgress not found" in a notebook kernel
    without ipywidgets, which is not a dependency)."""
    try:
        import ipywidgets  # noqa: F401, PLC0415
        from tqdm.auto import tqdm  # noqa: PLC0415
    except ImportError:
        from tqdm.std import tqdm  # noqa: PLC0415
    return tqdm(*args, **kwargs)
