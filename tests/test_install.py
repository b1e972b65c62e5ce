"""A data-only install: the data stages never import torch; `geoprep train` without it
says in one line what to install. The slow tests build real venvs (a wheel of the repo;
every core dependency at its floor) and run the data stages there."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BLOCK_TORCH = """
import sys
class NoTorch:  # any `import torch...` fails as in an environment without torch
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "torch":
            raise ImportError(f"No module named {name!r}")
sys.meta_path.insert(0, NoTorch())
"""
NO_TORCH = BLOCK_TORCH + "from geoprep.cli import main; main()"


def geoprep_without_torch(*args, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_TORCH, *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"})


def test_the_data_stages_run_without_torch(tmp_path):
    for args in (("synth", "raw", "--frames", 3, "--size", "160x64"), ("gravity", "raw"),
                 ("depth",), ("segment", "--model", "demo"), ("build-shards", "--format", "both"),
                 ("verify", "geoprep-work/shards")):
        run = geoprep_without_torch(*args, cwd=tmp_path)
        assert run.returncode == 0, (args, run.stderr)
    read = (BLOCK_TORCH + "from geoprep.shards.reader import iter_records\n"
            "print(sum(1 for _ in iter_records('geoprep-work/shards')))")
    run = subprocess.run([sys.executable, "-c", read], cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 0 and int(run.stdout) > 0, run.stderr


@pytest.mark.parametrize("command", ["train", "evaluate", "demo"])
def test_training_commands_without_torch_name_the_extra(tmp_path, command):
    run = geoprep_without_torch(command, cwd=tmp_path)
    assert run.returncode == 1
    assert run.stderr.strip().splitlines() == [
        f"error: `geoprep {command}` needs torch, which this install lacks: pip install "
        "'geoprep[train]' (keeps a torch you installed first, e.g. a CUDA build)"]


@pytest.mark.slow
@pytest.mark.parametrize("script", ["check_wheel.sh", "check_floors.sh"])
def test_install_scripts(script):
    """check_wheel: the repo's wheel in a fresh venv pulls no torch and the data stages run
    outside the repo. check_floors: the same with every core dependency at its floor."""
    run = subprocess.run(["bash", str(REPO / "scripts" / script)], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "data_stages: OK" in run.stdout
