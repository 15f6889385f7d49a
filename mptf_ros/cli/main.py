"""Entry point of the ``mptf`` command.

Each command lives in its own module with a ``register(app, bench)`` function, so heavy
imports (torch, faiss, gtsam) stay inside the command bodies and ``mptf --help`` is fast.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    help=(
        "MPTF-Net LiDAR place recognition: inspect inputs, simulate towns, replay bags, "
        "train, evaluate, export and benchmark.\n\n"
        "Examples:\n\n"
        "  mptf show ../shared/data/nuscenes/scan.pcd.bin --format nuscenes --out views.png\n\n"
        "  mptf slam drive.mcap --out slam_out\n\n"
        "  mptf bench preprocess"
    ),
    no_args_is_help=True,
    add_completion=False,
)
bench = typer.Typer(help="Benchmarks: medians measured in one run, printed as a table.", no_args_is_help=True)
app.add_typer(bench, name="bench")

# Command modules, each registering its commands on `app` and its benchmarks on `bench`.
COMMAND_MODULES = [
    "mptf_ros.cli.inputs",
    "mptf_ros.cli.database",
    "mptf_ros.cli.world",
    "mptf_ros.cli.replay",
    "mptf_ros.cli.slam",
    "mptf_ros.cli.train",
    "mptf_ros.cli.model",
]

for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app, bench)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
