"""Executes the research notebooks (nbclient, kernel `python3`) and checks what they produce.

The notebook runs on an in-memory copy (the saved notebook and its figures are not modified);
its figures go to a temporary folder through FMDEPTH_FIGURES_DIR. FMDEPTH_NOTEBOOK_STEPS, when
set in the environment of the test run, is passed on and shrinks the training budget; otherwise
the notebook's own (real) budget runs.
"""

from __future__ import annotations

import pathlib

import pytest

from suite_env import FAST_COMPILE_FLAG, subprocess_env

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

REPO = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _execute(name: str, figures: pathlib.Path, monkeypatch, timeout_s: int = 900):
    """Runs notebooks/<name> from the notebooks folder; returns the executed notebook object."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    # The kernel inherits this process's environment: point it at the repo and the temp folder,
    # and drop the test suite's 8 fake CPU devices (the notebook is single-device), keeping its
    # compile-time flag.
    monkeypatch.setenv("FMDEPTH_FIGURES_DIR", str(figures))
    monkeypatch.setenv("PYTHONPATH", subprocess_env()["PYTHONPATH"])
    monkeypatch.setenv("XLA_FLAGS", FAST_COMPILE_FLAG)
    client = nbclient.NotebookClient(
        nb,
        timeout=timeout_s,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOKS)}},
    )
    client.execute()  # raises CellExecutionError (with the cell and traceback) on any error
    return nb


def _outputs_text(nb) -> str:
    text = []
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if out.get("output_type") == "stream":
                text.append(out.get("text", ""))
            elif out.get("output_type") == "error":
                text.append("ERROR " + out.get("ename", ""))
    return "".join(text)


@pytest.mark.slow
def test_loss_landscape_notebook(tmp_path, monkeypatch):
    figures = tmp_path / "figures"
    # 40 training steps per FeatureNet instead of the notebook's 200: every cell, figure and table
    # is still made (what this test checks); the trained nets' basins are the saved notebook's.
    monkeypatch.setenv("FMDEPTH_NOTEBOOK_STEPS", "40")
    nb = _execute("loss_landscape.ipynb", figures, monkeypatch)
    text = _outputs_text(nb)
    assert "ERROR" not in text
    expected = [
        "featurenet_training.png",
        "landscape_textureless.png",
        "landscape_textured.png",
        "landscape_depth_textureless.png",
        "phi_pca.png",
    ]
    for name in expected:
        path = figures / name
        assert path.is_file(), (
            f"the notebook did not write {name} (wrote {sorted(p.name for p in figures.glob('*'))})"
        )
        with open(path, "rb") as handle:
            assert handle.read(8) == PNG_MAGIC, f"{path} is not a PNG"
        assert path.stat().st_size > 5_000, f"{path} is suspiciously small (an empty figure?)"
    # The basin table was printed for every sweep and both pixel sets, one column per loss.
    for sweep in ("depth_scale", "ry", "tx", "tz"):
        for pixels in ("textureless", "textured"):
            assert any(
                line.split()[:2] == [sweep, pixels] and len(line.split()) == 6
                for line in text.splitlines()
            ), f"basin table row {sweep}/{pixels} missing"
    # The saved notebook keeps its outputs (the README shows them), including the table.
    saved = nbformat.read(NOTEBOOKS / "loss_landscape.ipynb", as_version=4)
    assert "depth_scale  textureless" in _outputs_text(saved), (
        "saved notebook has no outputs; re-execute it"
    )
