"""``[pipeline] device`` / ``--device``: one check for every stage before anything runs, bad
device strings refused with one line, and the device-agnostic paths on the CPU."""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_cli import write_pipeline
from typer.testing import CliRunner

from pldmm.cli.app import app
from pldmm.engine.cache import OMRL_CODES
from pldmm.engine.errors import PipelineError
from pldmm.engine.progress import Reporter
from pldmm.engine.spec import spec_from_dict
from pldmm.stages import make_context
from pldmm_offline.device import DeviceError, parse_device, runtime_device

runner = CliRunner()
ROOT = Path(__file__).resolve().parent.parent
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
EVERY_STAGE = ("behavior", "collect", "train", "oracle", "adapt", "evaluate")
POLICY_STAGES = ("ppo", "combo", *OMRL_CODES)


def _every_stage_doc(doc: dict) -> dict:
    """The tiny pipeline with every optional stage (continuous actions, for COMBO and the
    offline meta-RL baselines)."""
    doc["pipeline"]["family"] = "point_robot"
    doc["behavior"] = {"timesteps": 300, "eval_episodes": 2}
    doc["evaluate"]["elites"] = 4
    return doc | {s: {} for s in ("oracle", *POLICY_STAGES)}


def _files(root) -> list[str]:
    return sorted(
        os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs
    )


@NO_CUDA
@pytest.mark.parametrize(
    "command, device",
    [("run", "cuda:0"), ("run", "cuda:3"), *((c, "cuda") for c in (*EVERY_STAGE, *POLICY_STAGES))],
)
def test_every_stage_refuses_cuda_on_a_machine_without_it_before_any_work(
    tmp_path, tiny_doc, command, device
):
    pipe = write_pipeline(tmp_path / "p.toml", _every_stage_doc(tiny_doc))
    lake = tmp_path / "lake"
    got = runner.invoke(
        app, [command, pipe, "--lake", str(lake), "-q", "--set", f"pipeline.device={device}"]
    )
    assert got.exit_code == 2, got.output
    line = got.stderr.strip()
    assert "\n" not in line and "no CUDA device" in line and repr(device) in line, line
    assert not lake.exists() or _files(lake) == ["_lake.json"]  # nothing committed or begun


@pytest.mark.parametrize(
    "device, message",
    [
        ("tpu", "is not a torch device"),
        ("cuda:x", "is not a torch device"),
        ("mps", "runs on cpu or cuda[:N], not on mps"),
        ("meta", "runs on cpu or cuda[:N], not on meta"),
    ],
)
def test_a_bad_device_string_is_one_line_of_bad_input(tmp_path, tiny_doc, device, message):
    tiny_doc["pipeline"]["device"] = device
    with pytest.raises(PipelineError) as e:
        spec_from_dict(tiny_doc)
    assert message in str(e.value) and "\n" not in str(e.value)
    pipe = write_pipeline(tmp_path / "p.toml", tiny_doc)
    got = runner.invoke(app, ["run", pipe, "--lake", str(tmp_path / "lake"), "-q"])
    assert got.exit_code == 2 and message in got.stderr and not (tmp_path / "lake").exists()


def test_cpu_and_cuda_strings_parse():
    assert parse_device("cpu") == torch.device("cpu")
    assert parse_device("cuda:1") == torch.device("cuda", 1)
    assert runtime_device("cpu") == torch.device("cpu")
    with pytest.raises(DeviceError):
        parse_device("")


@NO_CUDA
def test_make_context_is_the_one_check(tiny_run, tiny_doc):
    """The API and sweep workers build their context where the CLI does: a cuda pipeline is
    refused there, for every stage, before any stage is looked at."""
    lake, _, _ = tiny_run
    tiny_doc["pipeline"]["device"] = "cuda"
    with pytest.raises(PipelineError, match="no CUDA device"):
        make_context(lake, spec_from_dict(tiny_doc), Reporter(False))


# ----- a static guard against tensors made on the wrong device --------------------------------
# The modules whose tensors live on [pipeline] device. Every tensor factory called in them names
# its device, and every tensor read into numpy goes through .cpu() first: on a CPU-only machine
# nothing else catches a factory that defaults to the CPU while its inputs are on a GPU.
DEVICE_MODULES = [
    "pldmm_offline/adaptation.py",
    "pldmm_offline/combo.py",
    "pldmm_offline/device.py",
    "pldmm_offline/evaluation.py",
    "pldmm_offline/inference.py",
    "pldmm_offline/model.py",
    "pldmm_offline/planning.py",
    "pldmm_offline/ppo.py",
    "pldmm_offline/refine.py",
    "pldmm_offline/training.py",
    "pldmm_offline/vec_env.py",
    "pldmm_offline/baselines/*.py",
    "pldmm_offline/families/*.py",  # rewards, terminations, true dynamics: run on the device
    "pldmm_offline/omrl/*.py",
    "pipelines/context.py",
    "pipelines/policy_stages.py",
    "pipelines/stages.py",
]
FACTORIES = {
    "zeros", "ones", "empty", "full", "rand", "randn", "randint", "randperm", "tensor",
    "as_tensor", "from_numpy", "arange", "linspace", "eye", "Generator",
}  # fmt: skip


def _module_classes(tree: ast.AST) -> set[str]:
    return {
        n.name
        for n in ast.walk(tree)
        if isinstance(n, ast.ClassDef) and any("Module" in ast.unparse(b) for b in n.bases)
    }


def device_problems(source: str) -> list[str]:
    """Tensor factories without ``device=`` and ``.numpy()`` on anything but ``.cpu()``.

    Allowed: factories in the ``__init__`` of an ``nn.Module`` subclass, which builds its
    parameters and buffers on the CPU (from the seed, the same on every device) to be moved
    with ``.to(device)`` by its owner. ``torch.from_numpy`` has no ``device=``: use
    ``torch.as_tensor(..., device=...)``."""
    tree = ast.parse(source)
    modules, out = _module_classes(tree), []

    def visit(node: ast.AST, allowed: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.ClassDef):
                for f in child.body:
                    visit(f, child.name in modules and getattr(f, "name", "") == "__init__")
                continue
            if isinstance(child, ast.Call) and isinstance(child.func, ast.Attribute):
                fn = child.func
                factory = (
                    isinstance(fn.value, ast.Name)
                    and fn.value.id == "torch"
                    and fn.attr in FACTORIES
                )
                if factory and not allowed and not any(k.arg == "device" for k in child.keywords):
                    out.append(f"line {child.lineno}: {ast.unparse(child)[:80]} has no device=")
                if fn.attr == "numpy" and not (
                    isinstance(fn.value, ast.Call)
                    and isinstance(fn.value.func, ast.Attribute)
                    and fn.value.func.attr == "cpu"
                ):
                    out.append(f"line {child.lineno}: {ast.unparse(child)[:80]} without .cpu()")
            visit(child, allowed)

    visit(tree, False)
    return out


def test_the_guard_catches_what_it_guards_against():
    bad = "import torch\ndef f(x):\n    return torch.zeros(3) + x, x.numpy(), torch.from_numpy(x)\n"
    assert len(device_problems(bad)) == 3
    good = (
        "import torch\nfrom torch import nn\n"
        "class M(nn.Module):\n    def __init__(self):\n        self.w = torch.zeros(3)\n"
        "def f(x):\n    return torch.zeros(3, device=x.device), x.cpu().numpy()\n"
    )
    assert device_problems(good) == []


@pytest.mark.parametrize(
    "path", sorted({str(p.relative_to(ROOT)) for g in DEVICE_MODULES for p in ROOT.glob(g)})
)
def test_every_tensor_of_the_device_modules_is_made_on_a_named_device(path):
    assert device_problems((ROOT / path).read_text()) == [], path


@NO_CUDA
def test_bench_refuses_cuda_on_a_machine_without_it():
    for what in ("train", "mpc", "combo", "evaluate"):
        got = runner.invoke(app, ["bench", what, "--device", "cuda", "--json"])
        assert got.exit_code == 2, (what, got.output)
        assert "no CUDA device" in got.stderr and "\n" not in got.stderr.strip()
        with pytest.raises(json.JSONDecodeError):
            json.loads(got.stdout or "x")


@NO_CUDA
@pytest.mark.parametrize("device, message", [("cuda", "no CUDA device"), ("tpu", "not a torch")])
def test_gpu_script_refuses_a_device_this_machine_lacks_before_any_step(tmp_path, device, message):
    env = {**os.environ, "PY": sys.executable, "DEVICE": device, "OUT": str(tmp_path / "out")}
    got = subprocess.run(
        ["bash", str(ROOT / "bench" / "gpu.sh")], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert got.returncode == 2, got.stderr
    assert message in got.stderr and len(got.stderr.strip().splitlines()) == 1, got.stderr
    assert sorted(os.listdir(tmp_path / "out")) == ["log.txt"]  # no step ran


@NO_CUDA
def test_a_local_sweep_refuses_cuda_up_front(tmp_path, tiny_doc):
    """Local workers are this machine: a cell on cuda is one line and exit 2 before any unit."""
    from test_sweep import GRID, write_sweep

    tiny_doc["pipeline"]["device"] = "cuda"
    sweep = write_sweep(tmp_path, tiny_doc, GRID)
    lake = tmp_path / "lake"
    got = runner.invoke(app, ["sweep", "run", str(sweep), "--lake", str(lake), "-q"])
    assert got.exit_code == 2, got.output
    line = got.stderr.strip()
    assert "\n" not in line and "no CUDA device" in line and line.startswith("error: cell "), line
    assert not lake.exists()
