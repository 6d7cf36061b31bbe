"""Figures are written whole or not at all."""
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from probcal.errors import DatasetError  # noqa: E402
from probcal.plots import save_png_atomic  # noqa: E402


def test_a_failing_save_leaves_the_earlier_figure(tmp_path, monkeypatch):
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    out = save_png_atomic(fig, tmp_path / "f.png")
    first = out.read_bytes()
    assert first.startswith(b"\x89PNG")
    fig2, _ = plt.subplots()

    def broken(*args, **kwargs):
        raise OSError("disk full")
    monkeypatch.setattr(fig2, "savefig", broken)
    with pytest.raises(DatasetError, match="f.png: cannot write: disk full"):   # one line
        save_png_atomic(fig2, tmp_path / "f.png")
    assert out.read_bytes() == first and [p.name for p in tmp_path.iterdir()] == ["f.png"]
    assert not plt.get_fignums()                    # both figures closed
