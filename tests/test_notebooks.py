"""The notebooks run top to bottom (nbclient, kernel python3), all of them in the default suite, so they cannot rot."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
REPO = NB_DIR.parent


def _execute(name: str, timeout_s: int = 600):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = nbformat.read(NB_DIR / name, as_version=4)
    env_path = os.environ.get("PYTHONPATH", "")
    # the kernel inherits the environment: make the checkout importable without an installed package
    os.environ["PYTHONPATH"] = str(REPO) + (os.pathsep + env_path if env_path else "")
    os.environ.setdefault("MPLBACKEND", "Agg")
    try:
        client = nbclient.NotebookClient(nb, timeout=timeout_s, kernel_name="python3",
                                         resources={"metadata": {"path": str(NB_DIR)}})
        client.execute()
    finally:
        if env_path:
            os.environ["PYTHONPATH"] = env_path
        else:
            os.environ.pop("PYTHONPATH", None)
    return nb


def _outputs_text(nb) -> str:
    parts = []
    for c in nb.cells:
        for o in c.get("outputs", []):
            if "text" in o:
                parts.append(o["text"])
            data = o.get("data", {})
            for k in ("text/plain", "text/markdown"):
                if k in data:
                    parts.append(data[k])
    return "\n".join(parts)


def test_quick_start_runs():
    nb = _execute("01_quick_start.ipynb")
    text = _outputs_text(nb)
    assert "running " in text and "epochs solved" in text
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {})
               for c in nb.cells for o in c.get("outputs", []))


def test_factor_graph_vs_ekf_runs():
    text = _outputs_text(_execute("02_factor_graph_vs_ekf.ipynb"))
    assert "| run |" in text


def test_cycle_slips_runs():
    text = _outputs_text(_execute("03_cycle_slips.ipynb"))
    assert "injected" in text or "not in this build" in text


def test_real_data_vs_rtklib_runs():
    text = _outputs_text(_execute("04_real_data_vs_rtklib.ipynb"))
    assert "| run |" in text
