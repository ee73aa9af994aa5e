"""mhems.limits: the bounds that copy another module's value equal it, and the emulation's
numbers are refused at parse time (exit 2, one error line naming option, value and limit)."""

from __future__ import annotations

import pytest

from mhems import limits as L
from mhems.cycles import MAX_CYCLE_SAMPLES
from mhems.params import DWELL_MAX_S
from mhems.preview import MAX_HORIZON_STEPS
from mhems.preview.noisy import MAX_SIGMA_KMH


def test_copied_limits_equal_their_sources() -> None:
    """mhems.limits imports nothing heavy, so it copies these; they must not drift."""
    assert L.MAX_HORIZON_S == MAX_HORIZON_STEPS
    assert L.MAX_PREVIEW_SIGMA_KMH == MAX_SIGMA_KMH
    assert L.MAX_DWELL_S == DWELL_MAX_S
    assert L.MAX_MISSES == MAX_CYCLE_SAMPLES


BASE = ["emulate", "--cycle", "nedc", "--setting", "hybrid-cold", "--strategy", "rule-based", "--clock", "realtime",
        "--no-record"]


@pytest.mark.parametrize("extra, match", [
    (["--rtf", "1e9"], "argument --rtf: 1e9 is above the limit 1000 (mhems.limits.MAX_RTF)"),
    (["--rtf", "0"], "argument --rtf: 0 is below the lower limit 0.001"),
    (["--rtf", "nan"], "argument --rtf: 'nan' is not a finite number"),
    (["--max-misses", "-1"], "argument --max-misses: -1 is below the lower limit 0"),
    (["--max-misses", "10000000"], "above the limit 172801 (mhems.limits.MAX_MISSES)"),
    (["--timeout", "1e12"], "argument --timeout: 1e12 is above the limit 3600"),
    (["--domain-id", "999"], "argument --domain-id: 999 is above the limit 232"),
    (["--seed", "-4"], "argument --seed: -4 is below the lower limit 0"),
    (["--horizon", "1e8"], "argument --horizon: 1e8 is above the limit 120"),
    (["--speed-noise", "inf"], "argument --speed-noise: 'inf' is not a finite number"),
])
def test_emulate_numbers_are_refused_before_anything_starts(capsys, extra, match) -> None:
    from mhems_app.cli import main

    assert main([*BASE, *extra]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err and err.count("\n") == 1, err


def test_live_port_is_bounded(capsys) -> None:
    from mhems_app.cli import main

    assert main(["live", "--run-id", "abc", "--port", "70000"]) == 2
    assert "argument --port: 70000 is above the limit 65535 (mhems.limits.MAX_PORT)" in capsys.readouterr().err
