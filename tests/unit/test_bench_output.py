"""benchmarks/bench_output.py: what every benchmark's ``--markdown OUT`` and ``--json OUT`` write."""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "benchmarks"))

import bench_output  # noqa: E402


def test_report_prints_the_table_and_writes_both_files(tmp_path, capsys):
    md, js = tmp_path / "out.md", tmp_path / "out.json"
    assert bench_output.report("| a |\n|---|", str(md), str(js), {"psnr_db": np.float32(31.5)}) == 0
    assert capsys.readouterr().out == "| a |\n|---|\n"
    assert md.read_text(encoding="utf-8") == "| a |\n|---|\n"
    assert json.loads(js.read_text(encoding="utf-8")) == {"psnr_db": 31.5}   # a numpy scalar, as a float

