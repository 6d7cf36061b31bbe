"""Writing matplotlib figures: as a whole file or not at all (an earlier figure is never
left half-overwritten by a failing run)."""
from __future__ import annotations

import os
from pathlib import Path


def save_png_atomic(fig, path, dpi: int = 110) -> Path:
    """Save ``fig`` as PNG to a temporary sibling of ``path`` (missing parent folders
    created), then move it into place. Closes the figure (when pyplot made it). Returns
    ``path``; an OSError is a one-line DatasetError, and so is a ``path`` that is one of a
    dataset's or result's own files (:func:`probcal.dataset.check_output_file`)."""
    from probcal.dataset import check_output_file
    from probcal.errors import DatasetError

    path = Path(path)
    check_output_file(path, "the figure")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    except OSError as e:
        raise DatasetError(path, f"cannot write: {e.strerror or e}") from None
    finally:
        if getattr(fig.canvas, "manager", None) is not None:   # a pyplot figure
            import matplotlib.pyplot as plt
            plt.close(fig)
        try:
            tmp.unlink(missing_ok=True)
        except OSError:                       # e.g. its parent is a file: reported above
            pass
    return path
