"""``slungload bench``: every figure is measured (finite, positive) and the JSON says where; the comparison's rows
print as a table of their own."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from offboard import cli
from offboard.sim import bench, comparison


@pytest.mark.slow
def test_bench_measures_every_part_and_writes_them_as_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench.json"
    assert cli.main(["bench", "--calls", "1000", "--parts-only", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    data = json.loads(out.read_text())
    names = [f["name"] for f in data["figures"]]
    assert any(n.startswith("one control sample") for n in names) and any(n.startswith("a bridge step") for n in names)
    assert len(names) == 8 and data["machine"]
    assert names[0].startswith("the machine's pace") and names[-2].startswith("the machine's pace")
    *parts, memory = data["figures"]
    for figure in parts:
        assert math.isfinite(figure["median"]) and 0 < figure["median"] <= figure["p99"], figure
        assert figure["unit"] == "us" and figure["name"] in table and figure["values"] is None
    assert memory["name"] == "peak memory, this process" and memory["unit"] == "MB" and memory["median"] > 10
    assert memory["name"] in table


def test_the_comparisons_rows_are_a_second_table_with_every_column() -> None:
    cells = {key: 0.5 for key, _, _ in comparison.COLUMNS} | {"min_tension_n": None}
    figures = [bench.Figure("a part", 1.0, 2.0, "us"), bench.Figure("hover / (c) cascaded PID", 0.5, None, "m",
                                                                   "comparison", cells)]
    text = bench.table(figures)
    parts, compared = text.split("\n\n")
    assert "a part" in parts and "cascaded PID" not in parts
    header, rule, row = compared.splitlines()
    assert all(heading in header for _, heading, _ in comparison.COLUMNS)
    assert row.startswith("| hover / (c) cascaded PID | 0.5 |") and "|  |" in row  # the unknown tension: empty


def test_bench_refuses_too_few_calls_for_a_p99(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["bench", "--calls", "10"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--calls 10" in err


# A process that starts a grandchild holding about 200 MB, says so, and waits for its stdin to close.
HOLDER = """
import subprocess, sys
grandchild = subprocess.Popen([sys.executable, "-c", "import sys; b = bytearray(200 * 2**20); print(flush=True); "
                               "sys.stdin.read()"], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
grandchild.stdout.readline()
print("ready", flush=True)
sys.stdin.read()
grandchild.stdin.close()
grandchild.wait()
"""


def test_a_whole_runs_peak_memory_is_its_own_and_its_childrens() -> None:
    """The whole runs' memory is read from /proc (VmHWM of the process and its descendants), not from a child's
    ru_maxrss, which starts at the bench's own size: a small process whose grandchild holds 200 MB reads about
    200 MB, whatever the bench's size."""
    with subprocess.Popen([sys.executable, "-c", HOLDER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                          text=True) as holder:
        assert holder.stdout is not None and holder.stdin is not None
        assert holder.stdout.readline().strip() == "ready"
        peak = bench._peak_mb(holder.pid)
        holder.stdin.close()
        holder.wait(timeout=60)
    assert 200 <= peak < 300, peak
    assert bench._peak_mb(holder.pid) == 0.0  # gone
