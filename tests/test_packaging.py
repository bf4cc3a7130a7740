"""What `pip install .` installs: two import names only (``pldmm`` and ``pldmm_offline``), every
source module at its mapped place, the built-in pipeline files as data that ``pldmm run
quickstart`` finds, and the ``py.typed`` markers; ``pipelines/`` holds pipeline files only."""

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAPPED = {"lake": "pldmm/lake", "cli": "pldmm/cli", "pipelines": "pldmm/pipelines"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the sources (a build folder of this checkout could hold
    modules that no longer exist)."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for folder in ("pldmm_offline", "pldmm", "lake", "cli", "pipelines"):
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    pip = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]
    subprocess.run([*pip, "-w", str(out), str(src)], check=True, capture_output=True)
    (path,) = out.glob("*.whl")
    return path


def _installed_path(source: Path) -> str:
    rel = source.relative_to(ROOT).as_posix()
    top, _, rest = rel.partition("/")
    return f"{MAPPED[top]}/{rest}" if top in MAPPED else rel


def test_two_import_names_only(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if ".dist-info/" not in n}
    assert tops == {"pldmm", "pldmm_offline"}


def test_every_source_module_and_pipeline_file_is_installed(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    sources = [
        p
        for folder in ("pldmm_offline", "pldmm", "lake", "cli")
        for p in (ROOT / folder).rglob("*.py")
        if "__pycache__" not in p.parts
    ]
    pipelines = list((ROOT / "pipelines").rglob("*.toml"))
    typed = [ROOT / "pldmm" / "py.typed", ROOT / "pldmm_offline" / "py.typed"]
    missing = sorted(_installed_path(p) for p in [*sources, *pipelines, *typed])
    missing = [n for n in missing if n not in names]
    assert missing == []
    expected = {_installed_path(p) for p in sources}
    stale = sorted(n for n in names if n.endswith(".py") and n not in expected)
    assert stale == []
    expected = {_installed_path(p) for p in sources}
    stale = sorted(n for n in names if n.endswith(".py") and n not in expected)
    assert stale == []


def test_the_package_list_matches_the_source_folders():
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {"pldmm.pipelines"}  # data only: the pipeline files
    for folder, name in (
        ("pldmm_offline", "pldmm_offline"),
        ("pldmm", "pldmm"),
        ("lake", "pldmm.lake"),
        ("cli", "pldmm.cli"),
    ):
        for init in (ROOT / folder).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *parts)))
    assert listed == found


def test_pipelines_holds_pipeline_files_only():
    files = [p for p in (ROOT / "pipelines").rglob("*") if p.is_file()]
    assert files and all(p.suffix == ".toml" for p in files), [
        p.name for p in files if p.suffix != ".toml"
    ]


def test_an_installed_package_finds_its_built_in_pipelines(wheel, tmp_path):
    """From the wheel installed elsewhere (not this checkout), ``quickstart`` names the
    installed pipeline file and ``claims`` the installed sweep."""
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    code = (
        "from pldmm.engine.spec import find_file, load_spec; import pldmm;"
        "print(pldmm.__file__); print(find_file('quickstart'));"
        "print(find_file('claims', 'sweep'));"
        "print(load_spec('quickstart').name)"
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    init, pipeline, sweep, name = r.stdout.split()
    assert init.startswith(str(target)) and pipeline.startswith(str(target))
    assert pipeline.endswith("pldmm/pipelines/quickstart.toml")
    assert sweep.endswith("pldmm/pipelines/sweeps/claims.toml")
    assert name == "quickstart"


def test_the_architecture_lists_every_package():
    listed = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    text = (ROOT / "docs" / "architecture.md").read_text()
    missing = [p for p in listed if p not in text and f"{p.rpartition('.')[2]}/" not in text]
    assert missing == []


def test_a_name_finds_a_built_in_file_and_a_path_never_does(tmp_path, monkeypatch):
    from pldmm.engine.errors import PipelineError
    from pldmm.engine.spec import find_file, load_spec

    monkeypatch.chdir(tmp_path)  # no pipelines/ here
    assert find_file("quickstart") == ROOT / "pipelines" / "quickstart.toml"
    assert find_file("claims", "sweep") == ROOT / "pipelines" / "sweeps" / "claims.toml"
    assert find_file("./quickstart.toml") == Path("./quickstart.toml")  # a path, as given
    with pytest.raises(PipelineError, match="not found"):
        load_spec("./quickstart.toml")
    with pytest.raises(PipelineError, match=r"not found \(built-in pipelines: .*quickstart"):
        load_spec("no_such_pipeline")
    # report, metrics and lake publish/restore: a file, a built-in name, or else a key
    from pldmm.engine.spec import named_file

    assert named_file("claims") == ROOT / "pipelines" / "sweeps" / "claims.toml"
    assert named_file("quickstart") == ROOT / "pipelines" / "quickstart.toml"
    assert named_file("8545d843d967") is None  # an artifact key's prefix
