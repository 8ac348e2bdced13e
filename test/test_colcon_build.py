"""The ROS path: colcon identifies, builds and installs the package, and its executables run."""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from ros_harness import BOOTSTRAP_GUARD, ProbeNode, ProcessGroup, executable

pytestmark = pytest.mark.colcon

CHECKOUT = Path(__file__).resolve().parents[1]
PACKAGE = "vhmpc_ros"
BUILD_TIMEOUT_S = 300.0
DISCOVERY_TIMEOUT_S = 30.0

# Never copied into the workspace: environments, build products, caches.
_TOP_LEVEL_SKIP = {".venv", ".git", "build", "install", "log", "runs"}
_SKIP_ANYWHERE = shutil.ignore_patterns(
    "__pycache__", "*.egg-info", ".pytest_cache", ".ruff_cache", ".hypothesis"
)


@dataclass(frozen=True)
class ColconWorkspace:
    """A built workspace: its root, the package's install prefix and the tools' output."""

    root: Path
    prefix: Path
    list_output: str
    build_output: str


def _ignore(directory: str, names: list[str]) -> set[str]:
    skipped = set(_SKIP_ANYWHERE(directory, names))
    if Path(directory) == CHECKOUT:
        skipped |= _TOP_LEVEL_SKIP & set(names)
    elif Path(directory) == CHECKOUT / "bench":
        skipped |= {"cache"} & set(names)
    return skipped


def _colcon(args: list[str], cwd: Path, env: dict[str, str]) -> str:
    result = subprocess.run(
        [executable("colcon"), "--log-base", "log", *args],
        cwd=cwd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=BUILD_TIMEOUT_S,
        check=False,
    )
    assert result.returncode == 0, f"colcon {' '.join(args)} failed ({result.returncode}):\n{result.stdout}"
    return result.stdout


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> ColconWorkspace:
    """Copy the checkout into a fresh workspace and `colcon build` it with the venv's colcon."""
    root = tmp_path_factory.mktemp("colcon_ws")
    shutil.copytree(CHECKOUT, root / "src" / PACKAGE, ignore=_ignore, symlinks=True)
    env = {k: v for k, v in os.environ.items() if k != BOOTSTRAP_GUARD}
    for name in ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "CMAKE_PREFIX_PATH"):
        env.pop(name, None)  # build against nothing but this workspace
    env["COLCON_HOME"] = str(root / ".colcon")  # ignore the user's colcon defaults
    listed = _colcon(["list"], root, env)
    built = _colcon(["build"], root, env)
    return ColconWorkspace(root, root / "install" / PACKAGE, listed, built)


def _sourced(workspace: ColconWorkspace, *argv: str) -> list[str]:
    """Return argv that runs ``argv`` after sourcing the workspace's ``install/setup.bash``."""
    setup = workspace.root / "install" / "setup.bash"
    return ["bash", "-c", f'source "{setup}" && exec "$@"', "bash", *argv]


def test_colcon_identifies_an_ament_python_package(workspace: ColconWorkspace) -> None:
    rows = [line.split() for line in workspace.list_output.splitlines() if line.strip()]
    assert [PACKAGE, f"src/{PACKAGE}", "(ros.ament_python)"] in rows, workspace.list_output


@pytest.mark.parametrize(
    "relative",
    [
        f"lib/{PACKAGE}/planner",
        f"lib/{PACKAGE}/plant",
        f"lib/{PACKAGE}/vhmpc",
        f"share/ament_index/resource_index/packages/{PACKAGE}",
        f"share/{PACKAGE}/package.xml",
        f"share/{PACKAGE}/config/vhmpc.yaml",
    ],
)
def test_install_tree_holds(workspace: ColconWorkspace, relative: str) -> None:
    assert (workspace.prefix / relative).is_file(), workspace.build_output


def test_installed_executables_start_from_the_install_tree(
    workspace: ColconWorkspace, procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    lib = workspace.prefix / "lib" / PACKAGE
    procs.start("planner", _sourced(workspace, str(lib / "planner")))
    procs.start("plant", _sourced(workspace, str(lib / "plant")))

    ros_node.wait_for_nodes({"planner", "plant"}, timeout=DISCOVERY_TIMEOUT_S, procs=procs)

    assert procs.stop_all() == {"planner": 0, "plant": 0}, procs.report()


def test_sourced_workspace_imports_the_installed_code(
    workspace: ColconWorkspace, procs: ProcessGroup
) -> None:
    show = "import sim_plant.plant_node, vhmpc_ros.ros.planner_node as m; print(m.__file__)"
    proc = procs.start("import", _sourced(workspace, executable("python"), "-c", show))

    assert proc.wait(timeout=DISCOVERY_TIMEOUT_S) == 0, procs.report()
    site_packages = workspace.prefix / "lib"
    assert Path(proc.output().strip().splitlines()[-1]).is_relative_to(site_packages), procs.report()
