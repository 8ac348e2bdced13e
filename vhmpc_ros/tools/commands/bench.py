"""``vhmpc bench --out DIR``: the solve-time benchmark against the baselines (code in bench/).

bench/ is not part of the installed package: it runs as ``python -m bench.run_bench``
in a process of its own whose working directory is the source checkout, with
``--out`` made absolute first (it is the caller's directory that a relative one means).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

SOURCE_ROOT = Path(__file__).resolve().parents[3]


def main(argv: list[str] | None = None) -> int:
    """Run bench/run_bench.py from the source checkout; return its exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not (SOURCE_ROOT / "bench" / "run_bench.py").is_file():
        print(
            f"vhmpc bench: bench/ not found under {SOURCE_ROOT}; the benchmark runs from a source "
            "checkout (make bench)",
            file=sys.stderr,
        )
        return 2
    wants_rockit = not any(a.startswith("--methods") for a in argv) or any("rockit" in a for a in argv)
    if wants_rockit and importlib.util.find_spec("rockit") is None:
        print(
            "vhmpc bench: the rockit baseline needs rockit-meco (a bench-only extra): "
            "pip install -r bench/requirements.txt (make bench does it), "
            "or leave it out with --methods vhmpc,reference,naive",
            file=sys.stderr,
        )
        return 2
    command = [sys.executable, "-m", "bench.run_bench", *absolute_out(argv)]
    try:
        return subprocess.call(command, cwd=SOURCE_ROOT)
    except KeyboardInterrupt:  # the benchmark got the SIGINT too and stops
        return 130


def absolute_out(argv: list[str]) -> list[str]:
    """Return argv with the directory of ``--out DIR`` / ``--out=DIR`` made absolute."""
    out = list(argv)
    for i, arg in enumerate(out):
        if arg == "--out" and i + 1 < len(out):
            out[i + 1] = str(Path(out[i + 1]).resolve())
        elif arg.startswith("--out="):
            out[i] = "--out=" + str(Path(arg.split("=", 1)[1]).resolve())
    return out
