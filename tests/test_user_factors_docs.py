"""docs/graph.md: the touch-probe example runs as written and its printed gain holds."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "graph.md"

pytest.importorskip("numba")


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", DOC.read_text(), re.S)


def _errors(text: str) -> dict[str, float]:
    return {m.group(1): float(m.group(2)) for m in re.finditer(r"(without|with) the probe: mean position error ([\d.]+) mm",
                                                                 text)}


def test_the_probe_example_runs_and_shows_its_gain():
    code = _blocks("python")[-1]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(DOC), "exec"), {"__name__": "docs_graph_example"})
    got = _errors(out.getvalue())
    stated = _errors(_blocks("text")[-1])
    assert set(got) == set(stated) == {"without", "with"}
    assert got["with"] < 0.7 * got["without"]  # the gain the page describes (2.8x)
    for k in got:  # the page's figures are what the example prints (the simulation is seeded)
        assert got[k] == pytest.approx(stated[k], rel=0.05), (k, got[k], stated[k])


def test_the_page_names_the_key_functions_and_engines_that_exist():
    import cablepose
    from cablepose.config import ENGINES

    text = DOC.read_text()
    assert cablepose.pose_key(3) == 6 and cablepose.twist_key(3) == 7
    for e in ENGINES:
        assert f"--engine {e}" in text
