"""``vhmpc bench --out DIR``: the solve-time benchmark against the baselines (code in bench/)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

SOURCE_ROOT = Path(__file__).resolve().parents[3]


def main(argv: list[str] | None = None) -> int:
    """Run bench/run_bench.py from the source checkout."""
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
    if str(SOURCE_ROOT) not in sys.path:
        sys.path.insert(0, str(SOURCE_ROOT))
    from bench.run_bench import main as bench_main

    return bench_main(argv)
