"""The `langtable` command: one subcommand per module, imported lazily.

Each subcommand is also `python -m <module>`; every module exposes `main(argv) -> int` and
builds its own argparse parser, so `langtable SUB --help` is that module's help.
"""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "bench-sim": ("langtable.bench_sim", "benchmark env steps/s against gym-pusht"),
    "bench-oracle": ("eval.bench_oracle", "oracle success per task family"),
    "generate": ("data.generate", "generate oracle demonstrations (parallel, resumable)"),
    "inspect": ("data.inspect", "summarise a generated dataset"),
    "bench-data": ("data.bench", "examples/s delivered by the co-training loader"),
    "train": ("model.train", "train the VLA model"),
    "state-bc": ("model.state_bc", "train the privileged-state BC baseline (MLP on true positions)"),
    "bench-model": ("model.bench", "training throughput, MFU and action latency"),
    "eval": ("eval.run", "closed-loop evaluation with error bars and videos"),
    "offline": ("eval.offline", "held-out action agreement of a checkpoint; the copycat test"),
    "plot": ("eval.plot", "bar chart of several eval results"),
    "compare": ("eval.compare", "paired test of two eval results on the same scenes"),
    "demo": ("eval.demo", "roll out the shipped policy: table, video and GIF"),
}


def _usage() -> str:
    lines = ["usage: langtable SUBCOMMAND [options]   (langtable SUBCOMMAND --help)", "", "subcommands:"]
    lines += [f"  {name:<13} {desc}  (python -m {module})" for name, (module, desc) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"langtable: unknown subcommand {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
