"""README.md: its set-up commands are what CI runs, and its code blocks run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from geoprep.cli import app

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text(encoding="utf-8")


def blocks(language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", README, re.S | re.M)


def test_the_setup_commands_are_what_ci_runs():
    install, tests = blocks("bash")[:2]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    assert "pip install -c constraints.txt -e '.[dev]'" in install and "geoprep demo" in install
    assert "pip install --quiet -c constraints.txt -e '.[dev]'" in ci
    assert tests.strip() == ".venv/bin/python -m pytest -q" and "python -m pytest -q\n" in ci
    assert "torch==" in (REPO / "constraints.txt").read_text()


@pytest.fixture(scope="module")
def shards_folder(tmp_path_factory) -> Path:
    """A folder holding geoprep-work/ with Parquet and HDF5 shards of a synthetic drive."""
    root = tmp_path_factory.mktemp("readme")
    work = root / "geoprep-work"
    for args in (("synth", root / "raw", "--frames", 6, "--size", "320x96"),
                 ("gravity", root / "raw"), ("segment", "--model", "demo"),
                 ("build-shards", "--format", "both")):
        result = CliRunner().invoke(app, [*map(str, args), "-q", *(
            ("-w", str(work)) if args[0] != "synth" else ())])
        assert result.exit_code == 0, result.output
    return root


@pytest.mark.parametrize("index", range(len(blocks("python"))))
def test_readme_python_blocks_run(shards_folder, monkeypatch, tmp_path, capsys, index):
    monkeypatch.chdir(shards_folder)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))  # datasets' cache, not ~/.cache
    code = blocks("python")[index]
    exec(compile(code, f"README.md python block {index}", "exec"), {"__name__": "__readme__"})
    assert capsys.readouterr().out.strip()  # each block prints what it read


def test_readme_has_the_four_readers_and_the_docs_it_links():
    code = "\n".join(blocks("python"))
    for reader in ("pd.read_parquet", "load_dataset", "h5py.File", "ShardDataset"):
        assert reader in code
    for doc in ("docs/design.md", "docs/benchmarks.md"):
        assert f"]({doc}" in README and (REPO / doc).is_file()
