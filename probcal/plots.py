"""Writing matplotlib figures: as a whole file or not at all (an earlier figure is never
left half-overwritten by a failing run)."""
from __future__ import annotations

import os
from pathlib import Path


def save_png_atomic(fig, path, dpi: int = 110) -> Path:
    """Save ``fig`` as PNG to a temporary sibling of ``path``, then move it into place.
    Closes the figure. Returns ``path``."""
    import matplotlib.pyplot as plt

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
    try:
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path
