"""The paper reproduction's outputs are written atomically: a failure half-way leaves the
previous results.csv / fig6.png / fig7.png as they were."""

from __future__ import annotations

from pathlib import Path

import pytest

from mhems_offline.studies import paper_figures as fg
from mhems_offline.studies import paper_report as rp


class _Boom(dict):
    """A run record that fails when the CSV writer reaches it."""

    def get(self, key, default=None):
        raise RuntimeError("bad run record")


def _rows() -> list[dict]:
    keys = [f"l_per_100km[{s}]" for s in fg.SETTINGS] + ["saving_warm_pct", "saving_cold_pct"]
    return [{"cycle": c, **{k: 5.0 for k in keys}} for c in ("nedc", "jc08")]


def test_results_csv_survives_a_failed_write(tmp_path: Path) -> None:
    out = tmp_path / "results.csv"
    out.write_text("old,results\n")
    with pytest.raises(RuntimeError, match="bad run record"):
        rp.write_csv(out, [{"cycle": "nedc", "fuel_g": 1.0}, _Boom()])
    assert out.read_text() == "old,results\n"
    rp.write_csv(out, [{"cycle": "nedc", "fuel_g": 1.0}])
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
        rp.plot_fig6(fig6, _rows())
    with pytest.raises(OSError, match="No space"):
        rp.plot_fig7(fig7, {"hybrid-cold": tr})
    assert fig6.read_bytes() == b"old figure" and fig7.read_bytes() == b"old figure"
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", real)
    rp.plot_fig6(fig6, _rows())
    rp.plot_fig7(fig7, {"hybrid-cold": tr, "hybrid-warm": tr})
    for p in (fig6, fig7):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_pct_above_refuses_a_fuel_against_an_objective() -> None:
    assert fg.pct_above(fg.fuel(102.0), fg.fuel(100.0)) == pytest.approx(2.0)
    assert fg.pct_above(fg.objective(103.0), fg.objective(100.0)) == pytest.approx(3.0)
    assert fg.pct_above(fg.fuel(None), fg.fuel(100.0)) is None
    with pytest.raises(TypeError, match="a fuel figure compared with a objective figure"):
        fg.pct_above(fg.fuel(102.0), fg.objective(100.0))
    with pytest.raises(TypeError, match="two Figure values"):
        fg.pct_above(102.0, fg.fuel(100.0))  # a bare number has no basis
    with pytest.raises(TypeError, match="compare like with like"):
        fg.saving_pct(fg.fuel(400.0), fg.objective(300.0))


def _run(cycle: str, setting: str, fuel_g: float, *, with_theta: bool = True, penalty_g: float = 0.0,
         dp_objective_g: float | None = None, starts: int = 0, **kw) -> dict:
    obj = fuel_g + penalty_g
    return {"cycle": cycle, "setting": setting, "with_theta": with_theta, "powertrain": setting.split("-")[0],
            "fuel_g": fuel_g, "penalty_g": penalty_g, "objective_g": obj,
            "dp_objective_g": obj - 1.0 if dp_objective_g is None else dp_objective_g,
            "interpolation_gap_g": 1.0, "engine_starts": starts, "warmup_s": kw.get("warmup_s", 900.0),
            "fuel_l_per_100km": 5.0, "engine_only_s": kw.get("engine_only_s"),
            "first_engine_off_s": kw.get("first_engine_off_s"), "infeasible_steps": 0}


def _paper_runs(c: str = "nedc") -> list[dict]:
    return [_run(c, "conventional-cold", 440.0), _run(c, "conventional-warm", 400.0),
            _run(c, "hybrid-cold", 357.0, penalty_g=12.0, dp_objective_g=371.0, starts=24, warmup_s=1060.0,
                 engine_only_s=143.0, first_engine_off_s=25.0),
            _run(c, "hybrid-warm", 305.0, penalty_g=10.0, starts=20),
            _run(c, "hybrid-warm-empty", 312.0, penalty_g=11.0, starts=22),
            _run(c, "hybrid-cold", 358.6, with_theta=False, penalty_g=16.0, starts=32)]


def test_derive_compares_like_with_like_and_splits_the_saving_lost() -> None:
    rows, ov = fg.derive(_paper_runs(), ("nedc",), {"nedc": 1180})
    r = rows[0]
    # no theta in fuel: 358.6 against 357.0 (fuel); in objective: 374.6 against 369.0; against J_0 371
    assert r["no_theta_extra_pct"] == pytest.approx(100 * (358.6 / 357.0 - 1))
    assert r["no_theta_extra_objective_pct"] == pytest.approx(100 * (374.6 / 369.0 - 1))
    assert r["no_theta_extra_vs_dp_pct"] == pytest.approx(100 * (374.6 / 371.0 - 1))
    assert r["no_theta_extra_vs_dp_pct"] > 0  # the old figure (fuel against J_0) read -3.3 .. -6.3 %
    assert r["objective_g[hybrid-cold]"] == pytest.approx(369.0) and r["penalty_g[hybrid-cold]"] == 12.0
    # the saving lost = rotor part + temperature part
    warm, empty, cold = (100 * (400 - 305) / 400, 100 * (400 - 312) / 400, 100 * (440 - 357) / 440)
    assert r["saving_warm_empty_pct"] == pytest.approx(empty)
    assert r["saving_lost_rotor_points"] == pytest.approx(warm - empty)
    assert r["saving_lost_temperature_points"] == pytest.approx(empty - cold)
    assert r["saving_lost_rotor_points"] + r["saving_lost_temperature_points"] == pytest.approx(r["saving_lost_points"])
    assert ov["saving_lost_rotor_points"] == [pytest.approx(warm - empty)] * 2


def test_markdown_names_fuel_objective_no_theta_split_and_fig7(tmp_path: Path) -> None:
    runs = _paper_runs()
    rows, ov = fg.derive(runs, ("nedc",), {"nedc": 1180})
    on = [dict(r, engine_only_s=163.0, first_engine_off_s=160.0, fuel_g=r["fuel_g"] + 3) if r["powertrain"] == "hybrid"
          else r for r in runs if r["with_theta"]]
    for r in on:
        if r["powertrain"] == "hybrid":
            r["warmup_s"] = 1010.0
    rule_rows, rule_ov = fg.derive(on, ("nedc",), {"nedc": 1180})
    res = fg.PaperResult(runs, rows, ov, 1.0, rule={"key": "modes.flywheel_engage_min_j", "source": "assumed",
                                                    "table_j": 0.0, "toggled_j": 30000.0},
                         rule_per_cycle=rule_rows, rule_overall=rule_ov)
    md = tmp_path / "results.md"
    rp.write_markdown(md, res, ("nedc",))
    text = md.read_text()
    assert "`dp_fuel_g`" not in text and "the DP's own optimum" not in text
    assert "## Fuel and objective (hybrid cold)" in text and "| NEDC | 357.00 g | 12.00 g | 369.00 g | 371.00 g |" in text
    assert "## EMS without theta on the cold plant: in fuel and in objective" in text
    assert "## The saving lost by the cold start, split" in text and "rotor part" in text
    assert "## The Fig. 7 start: the flywheel engagement rule on and off" in text
    assert "| NEDC | - / - | 25 s / 160 s | 143 s / 163 s | 160 s |" in text  # no mode trace: "-"
    assert "30 kJ" in text
