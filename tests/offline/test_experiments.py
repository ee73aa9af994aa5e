"""The paper reproduction's outputs are written atomically: a failure half-way leaves the
previous results.csv / fig6.png / fig7.png as they were."""

from __future__ import annotations

from pathlib import Path

import pytest

from mhems_offline import experiments as ex


class _Boom(dict):
    """A run record that fails when the CSV writer reaches it."""

    def get(self, key, default=None):
        raise RuntimeError("bad run record")


def _rows() -> list[dict]:
    keys = [f"l_per_100km[{s}]" for s in ex.SETTINGS] + ["saving_warm_pct", "saving_cold_pct"]
    return [{"cycle": c, **{k: 5.0 for k in keys}} for c in ("nedc", "jc08")]


def test_results_csv_survives_a_failed_write(tmp_path: Path) -> None:
    out = tmp_path / "results.csv"
    out.write_text("old,results\n")
    with pytest.raises(RuntimeError, match="bad run record"):
        ex.write_csv(out, [{"cycle": "nedc", "fuel_g": 1.0}, _Boom()])
    assert out.read_text() == "old,results\n"
    ex.write_csv(out, [{"cycle": "nedc", "fuel_g": 1.0}])
    assert out.read_text().splitlines()[1].startswith("nedc,")
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_figures_are_png_and_survive_a_failed_write(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import matplotlib.figure

    fig6, fig7 = tmp_path / "fig6.png", tmp_path / "fig7.png"
    for p in (fig6, fig7):
        p.write_bytes(b"old figure")
    tr = {"t": [0, 1, 2], "v_kmh": [0, 5, 9], "mode": [3, 1, 2], "sigma": [0, 0, 0.5], "e_kj": [0, 1, 2],
          "theta_c": [20, 21, 22]}
    real = matplotlib.figure.Figure.savefig

    def half_written(self, fname, **kwargs):
        Path(fname).write_bytes(b"\x89PNG half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", half_written)
    with pytest.raises(OSError, match="No space"):
        ex.plot_fig6(fig6, _rows())
    with pytest.raises(OSError, match="No space"):
        ex.plot_fig7(fig7, {"hybrid-cold": tr})
    assert fig6.read_bytes() == b"old figure" and fig7.read_bytes() == b"old figure"
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", real)
    ex.plot_fig6(fig6, _rows())
    ex.plot_fig7(fig7, {"hybrid-cold": tr, "hybrid-warm": tr})
    for p in (fig6, fig7):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
