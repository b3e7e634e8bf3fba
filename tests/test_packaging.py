"""The distribution maps adapters/ and eval/ to gsff_plugin.adapters / gsff_plugin.eval in every install mode."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_editable_install_maps_subpackages():
    import gsff_plugin.adapters
    import gsff_plugin.eval

    assert Path(gsff_plugin.adapters.__file__).resolve() == ROOT / "adapters" / "__init__.py"
    assert Path(gsff_plugin.eval.__file__).resolve() == ROOT / "eval" / "__init__.py"


@pytest.mark.slow
def test_wheel_holds_subpackages_and_imports_from_a_normal_install(tmp_path):
    # built from a copy of the sources, so setuptools' build/ folder is not left in the checkout
    source = tmp_path / "source"
    top_level_outputs = {ROOT / "build", ROOT / "dist"}
    shutil.copytree(ROOT, source, ignore=lambda folder, names: [
        name for name in names if name.startswith(".") or name.endswith(".egg-info") or name == "__pycache__"
        or Path(folder, name) in top_level_outputs])
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
         str(source)],
        check=True,
    )
    (wheel,) = tmp_path.glob("gsff_plugin-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    # Every module of the source tree is in the wheel, under its installed name.
    for folder, installed in (("gsff_plugin", "gsff_plugin"), ("adapters", "gsff_plugin/adapters"),
                              ("eval", "gsff_plugin/eval")):
        for module in (ROOT / folder).rglob("*.py"):
            assert f"{installed}/{module.relative_to(ROOT / folder).as_posix()}" in names
    assert not any(name.startswith(("adapters/", "eval/", "tests/")) for name in names)

    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True)
    # -S: no site-packages, so neither the editable finder nor the checkout can answer the import.
    probe = ("import importlib.util as u; "
             "print(u.find_spec('gsff_plugin.adapters').origin); print(u.find_spec('gsff_plugin.eval').origin)")
    out = subprocess.run([sys.executable, "-S", "-c", probe], cwd=tmp_path, env={"PYTHONPATH": str(target)},
                         check=True, capture_output=True, text=True).stdout.split()
    assert out == [str(target / "gsff_plugin" / "adapters" / "__init__.py"),
                   str(target / "gsff_plugin" / "eval" / "__init__.py")]


def test_cli_version_and_help():
    from gsff_plugin import __version__

    gsff = Path(sys.executable).parent / "gsff"  # the console script of this environment
    out = subprocess.run([str(gsff), "--version"], capture_output=True, text=True, check=True).stdout
    assert out.strip() == f"gsff-plugin {__version__}"
    help_text = subprocess.run([sys.executable, "-m", "gsff_plugin", "--help"], capture_output=True, text=True,
                               check=True).stdout
    assert "usage: gsff" in help_text


def test_ci_runs_the_readme_set_up_and_test_commands_verbatim():
    """The README's two set-up commands (the lines after its "# 1." and "# 2." comments) are command lines of
    .ci/run, in that order: CI installs and tests exactly as a new user does."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    commands = [readme[index + 1] for index, line in enumerate(readme) if line.startswith(("# 1. ", "# 2. "))]
    assert len(commands) == 2 and "pip install" in commands[0] and "pytest" in commands[1]
    ci_lines = [line for line in (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
                if line and not line.startswith("#")]
    assert [line for line in ci_lines if line in commands] == commands
