#!/usr/bin/env python3
"""The fuzz table of issue 26: run the whole fuzz suite and count the outcomes per category.

    .venv/bin/python scripts/fuzz_table.py            # both parts (about 6 minutes on 2 cores)
    .venv/bin/python scripts/fuzz_table.py --no-files # the CLI and sweep-spec part only (1 minute)

Part 1 runs tests/src/test_fuzz.py (cycle CSV, fuel map, YAML, MCAP, npz) under pytest with
``MHEMS_FUZZ_LOG`` set: its ``_run`` writes one line per input (the outcome, the time, the
process's peak RSS so far). Part 2 generates the CLI-argument and sweep-spec inputs of
tests/src/test_fuzz_cli.py and runs them in its capped child. The table: inputs tried /
clear errors / tracebacks / hangs / files lost / accepted wrongly / peak RSS, per category.
File categories have no "accepted wrongly" classifier (a mutated file may be valid):
shown as "-".
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
CATEGORY = {"test_fuzz_cycle_csv": "cycle CSV", "test_fuzz_fuel_map_csv": "fuel map CSV",
            "test_fuzz_params_yaml": "plant YAML", "test_fuzz_dp_yaml": "DP YAML",
            "test_fuzz_settings_yaml": "settings YAML", "test_fuzz_mcap": "MCAP", "test_fuzz_mcap_plot": "MCAP",
            "test_fuzz_npz": "npz"}
COLUMNS = ("inputs tried", "clear errors", "tracebacks", "hangs", "files lost", "accepted wrongly", "peak RSS MiB")


def file_part(log: Path) -> tuple[dict[str, collections.Counter], dict[str, float], int]:
    env = dict(os.environ, MHEMS_FUZZ_LOG=str(log))
    p = subprocess.run([PY, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/src/test_fuzz.py"], cwd=REPO,
                       env=env, capture_output=True, text=True)
    print(p.stdout.strip().splitlines()[-1] if p.stdout.strip() else p.stderr[-500:], file=sys.stderr)
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    peak: dict[str, float] = collections.defaultdict(float)
    for line in log.read_text().splitlines() if log.exists() else []:
        r = json.loads(line)
        cat = CATEGORY.get(r["test"], r["test"])
        counts[cat][r["outcome"]] += 1
        peak[cat] = max(peak[cat], r["peak_rss_kib"] / 1024)
    return counts, peak, p.returncode


def cli_part(tmp: Path) -> tuple[dict[str, collections.Counter], dict[str, float], dict]:
    sys.path.insert(0, str(REPO / "tests" / "src"))
    import test_fuzz_cli as t

    cases = t._collect(t.argv_cases(), t.N_ARGV) + t._collect(t.spec_cases(), t.N_SPECS)
    results, peak_kib, damage = t.run_cases(cases, tmp)
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for r in results:
        v = t.verdict(r)
        cat = "CLI arguments" if r["category"] == "cli" else "sweep specs"
        counts[cat][{"ok": "clear error" if r["rc"] == 2 else "accepted"}.get(v, v)] += 1
        if r.get("err_chars", 0) > 1000:
            counts[cat]["overlong message"] += 1
    lost = len(damage["lost"]) + len(damage["changed"])
    if lost:
        counts["CLI arguments"]["files lost"] += lost
    return counts, {"CLI arguments": peak_kib / 1024, "sweep specs": peak_kib / 1024}, damage


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-files", action="store_true", help="skip part 1 (the file categories)")
    args = ap.parse_args()
    rows: dict[str, collections.Counter] = {}
    peaks: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as d:
        if not args.no_files:
            c, p, _rc = file_part(Path(d) / "fuzz.jsonl")
            rows.update(c)
            peaks.update(p)
        c, p, _ = cli_part(Path(d))
        rows.update(c)
        peaks.update(p)
    print("| category | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    total: collections.Counter = collections.Counter()
    for cat, c in rows.items():
        n = sum(v for k, v in c.items() if k != "overlong message")
        wrong = c["accepted wrongly"] if cat in ("CLI arguments", "sweep specs") else "-"
        print(f"| {cat} | {n} | {c['clear error']} | {c['traceback']} | {c['hang']} | {c['files lost']} | {wrong} | "
              f"{peaks.get(cat, 0):.0f} |")
        total.update(c)
        total["inputs"] += n
    print(f"| **all** | {total['inputs']} | {total['clear error']} | {total['traceback']} | {total['hang']} | "
          f"{total['files lost']} | {total['accepted wrongly']} | {max(peaks.values(), default=0):.0f} |")
    if total["overlong message"]:
        print(f"\n{total['overlong message']} clear error(s) with a message over 1000 characters")
    return 0 if not (total["traceback"] or total["hang"] or total["files lost"] or total["accepted wrongly"]) else 1


if __name__ == "__main__":
    sys.exit(main())
